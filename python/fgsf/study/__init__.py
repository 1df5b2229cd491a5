"""Studies: grids of training runs (:mod:`fgsf.study.spec`), executed on local workers or Ray
(:mod:`fgsf.study.runner`), and the tables and figures made from their run directories
(:mod:`fgsf.study.report`, :mod:`fgsf.study.plots`).

It builds on :mod:`fgsf.rl` and the kernel; nothing below imports it.
"""
