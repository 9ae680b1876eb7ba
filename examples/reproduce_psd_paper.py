"""Reproduce the PSD paper's tables: ``python examples/reproduce_psd_paper.py --help``.

The reproduction lives in the package (:mod:`lumenpose.fusion.reproduce.psd_paper`), so that
``lumenpose reproduce psd`` runs it from an installed wheel too; read it there.
"""

from lumenpose.fusion.reproduce.psd_paper import main

if __name__ == "__main__":
    raise SystemExit(main())
