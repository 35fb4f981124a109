"""``python -m povl`` runs the command line."""

from povl.cli import run

if __name__ == "__main__":  # not when a spawned worker process imports this module
    run()
