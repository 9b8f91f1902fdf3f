"""``python -m torchcoadapt.play``: a person in the loop (:mod:`torchcoadapt.play`)."""

import sys

from torchcoadapt.config.compose import freeze_imports
from torchcoadapt.play.cli import main
from torchcoadapt.records.entry import run_app

if __name__ == "__main__":
    freeze_imports()
    sys.exit(run_app("play", main))
