"""Dynamics benchmark (issue: core). Same as ``jaxmesh bench``.

Usage::

    python experiments/bench_dynamics.py [--quick] [--out results/bench]

See :mod:`jaxmesh.bench` for what is measured. Writes ``dynamics.md`` and ``dynamics.json``.
"""

from jaxmesh.bench import main

if __name__ == "__main__":
    raise SystemExit(main())
