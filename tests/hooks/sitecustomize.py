"""Started in every Python process the tests start: the faults a test asks for (``compare_faults``), if it asks."""

import os

from compare_faults import FAIL_ENV_VAR, KILL_ENV_VAR, install

if os.environ.get(FAIL_ENV_VAR) or os.environ.get(KILL_ENV_VAR):
    install()
