"""``python -m torchcoadapt.fit``: see :mod:`torchcoadapt.fit.app`."""

import sys

from torchcoadapt.config.compose import freeze_imports
from torchcoadapt.fit.app import main
from torchcoadapt.records.entry import run_app

if __name__ == "__main__":
    freeze_imports()
    sys.exit(run_app("fit", main))
