import os

# Tests must not depend on which GL the machine has; the package picks one, tests only
# keep Mesa's thread count small on the 2-core CI machine.
os.environ.setdefault("LP_NUM_THREADS", "1")

import torch  # noqa: E402,F401  -- before any Mesa load, as the package itself does.
