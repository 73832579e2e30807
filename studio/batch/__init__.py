"""``python -m studio batch CATALOGUE --out DIR``: many reconstructions on Ray.

- :mod:`studio.batch.catalogue` reads a catalogue (a folder of datasets or a CSV) and expands
  ``--sweep`` values into named runs;
- :mod:`studio.batch.results` writes ``results.csv`` / ``results.md`` atomically and reads
  finished runs back for a rerun;
- :mod:`studio.batch.driver` (imports Ray, an optional dependency: ``pip install -e
  ".[batch]"``) submits each run as one task (``studio.recipe.fit_run``: reconstruct + evaluate)
  and collects the rows.
"""

from studio.batch.catalogue import CatalogueError, Entry, read_catalogue, runs_of
from studio.batch.results import RESULT_COLUMNS, read_finished, write_results

__all__ = ["CatalogueError", "Entry", "RESULT_COLUMNS", "read_catalogue", "read_finished", "runs_of", "write_results"]
