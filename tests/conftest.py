import os

# Before any test module imports torch (see studio/__init__.py for the measurement).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
