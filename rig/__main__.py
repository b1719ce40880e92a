"""``python -m rig``: same as the ``rig`` console script."""

from rig.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
