"""``python -m torchcoadapt.play``: a person in the loop (:mod:`torchcoadapt.play`)."""

from torchcoadapt.config.compose import freeze_imports
from torchcoadapt.play.cli import main

if __name__ == "__main__":
    freeze_imports()
    main()
