"""``python -m twoxplat`` (e.g. under ``torchrun -m twoxplat finetune ...``): the ``2xplat`` command line."""

from twoxplat.cli.main import app

app()
