"""``python -m torchcoadapt.fit``: see :mod:`torchcoadapt.fit.app`."""

import sys

from torchcoadapt.config.compose import freeze_imports
from torchcoadapt.fit.app import main

if __name__ == "__main__":
    freeze_imports()
    sys.exit(main())
