"""``python -m povl`` runs the command line."""

from povl.cli import main

main()
