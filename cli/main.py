"""Entry point: imports every command module so that it registers on ``app``."""
from __future__ import annotations

import os

# idle OpenMP threads of torch and numba sleep instead of spinning, so one other CPU-bound process on the
# machine costs a run its share of the cores, not 5x (set before anything imports torch; a user's own
# setting wins)
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from .app import app, main  # noqa: F401,E402

# command modules, in the order --help lists them (the order a user meets them)
# from . import cmd_<name>  (one line per command module)
from . import cmd_run  # noqa: F401,E402
from . import cmd_sfm  # noqa: F401,E402
from . import cmd_infer  # noqa: F401,E402
from . import cmd_fuse  # noqa: F401,E402
from . import cmd_mesh  # noqa: F401,E402
from . import cmd_eval  # noqa: F401,E402
from . import cmd_preview  # noqa: F401,E402
from . import cmd_view  # noqa: F401,E402
from . import cmd_weights  # noqa: F401,E402
from . import cmd_train  # noqa: F401,E402
from . import cmd_synthetic  # noqa: F401,E402

if __name__ == "__main__":
    main()
