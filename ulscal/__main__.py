"""``python -m ulscal``: the ``ulscal`` command line."""

from ulscal.cli.main import main

if __name__ == "__main__":
    raise SystemExit(main())
