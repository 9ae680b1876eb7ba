"""Reproduce the CCD paper's tables: ``python examples/reproduce_ccd_paper.py --help``.

The reproduction lives in the package (:mod:`lumenpose.fusion.reproduce.ccd_paper`), so that
``lumenpose reproduce ccd`` runs it from an installed wheel too; read it there.
"""

from lumenpose.fusion.reproduce.ccd_paper import main

if __name__ == "__main__":
    raise SystemExit(main())
