"""``python -m opeb_cli``: the same as the ``opeb`` console script."""

from opeb_cli.app import main

if __name__ == "__main__":
    main()
