import sys

import studio

# One compute thread and no server: spin OpenMP threads when the machine is idle (see
# studio.spin_if_idle). Decided before torch loads, which the CLI module does.
# (Not for --help: it computes nothing, and the choice samples the CPU for 0.3 s.)
if len(sys.argv) > 1 and sys.argv[1] in ("reconstruct", "evaluate", "render", "synth", "poses") and not {"-h", "--help"} & set(sys.argv):
    studio.spin_if_idle()

from studio.cli import main  # noqa: E402

if __name__ == "__main__":
    main()
