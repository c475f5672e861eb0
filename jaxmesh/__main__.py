"""``python -m jaxmesh`` runs the ``jaxmesh`` command."""

from .cli import main

if __name__ == "__main__":
    raise SystemExit(main())
