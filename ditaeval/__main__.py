"""``python -m ditaeval``: the command line, as torchrun starts it (``-m ditaeval train ...``)."""

from ditaeval.cli import main

main()
