"""pytest (``--doctest-modules``): without gym-aloha, an optional extra, the module subclassing its tasks is skipped."""

import importlib.util

collect_ignore = [] if importlib.util.find_spec("gym_aloha") else ["tasks.py"]
