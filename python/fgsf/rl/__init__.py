"""The research harness: Soft Actor-Critic on the DeepMind Control Suite with the thesis's
methods and diagnostics, one run at a time (``fgsf train``).

It builds on the kernel (:mod:`fgsf`) and knows nothing of studies: :mod:`fgsf.rl.config` (the
run's settings), :mod:`fgsf.rl.methods` (the methods, one module each, and their registry),
:mod:`fgsf.rl.sac`, :mod:`fgsf.rl.train` (the loop), :mod:`fgsf.rl.layout` (run directories),
:mod:`fgsf.rl.metrics` and :mod:`fgsf.rl.checkpoint`.
"""
