"""``python -m lidarseg_cli`` runs the ``lidarseg`` executable."""

from lidarseg_cli.cli.app import run

if __name__ == "__main__":
    run()
