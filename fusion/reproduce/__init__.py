"""The papers' experiments reproduced (``lumenpose reproduce ccd|psd``): each module's
``main(argv)`` prints its tables beside the paper's and can write them as JSON.

- :mod:`lumenpose.fusion.reproduce.ccd_paper`: seed 000, Tables 3-8 and Figure 4.
- :mod:`lumenpose.fusion.reproduce.psd_paper`: seed 001, the 44-position experiment.
"""
