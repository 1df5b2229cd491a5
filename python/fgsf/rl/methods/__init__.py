"""The methods against the primacy bias, applied around SAC's updates, and their registry.

A method is one module: an :class:`Intervention` subclass with the hooks it needs, its settings
record (a typed :class:`~fgsf.rl.options.Options`: flags ``--NAME``, ``config.json``'s
``options``, defaults, help and checks) and its :class:`Method` record: its name
(``--method NAME``, the run directory's METHOD), and its colour in ``fgsf plot`` (a colour cycle
where it names none). The values it records in ``metrics.csv`` are whatever its ``metrics()``
returns; its record's ``columns`` says what each one means (the docs' metrics page reads them).
A method is told its settings and the run's seed and sizes (:class:`RunContext`), and gets the
agent at every hook. Registering the record is all it takes for ``fgsf train``,
``fgsf study``, ``fgsf report`` and ``fgsf plot`` to run it::

    from dataclasses import dataclass
    from fgsf.rl.methods import Intervention, Method, register
    from fgsf.rl.options import Options, setting

    @dataclass(frozen=True)
    class ShrinkOptions(Options):
        shrink: float = setting(0.8, "weight factor at each shrink")

    class Shrink(Intervention[ShrinkOptions]): ...

    register(Method("shrink", Shrink, "multiply every weight", options=ShrinkOptions))

A package makes its methods visible to every ``fgsf`` command, subprocesses included, with an
entry point in the group ``fgsf.methods`` naming the module that registers them. The built-ins
register themselves the same way, each from its module: ``sac`` (no intervention, the base
itself, :mod:`~fgsf.rl.methods.registry`), :mod:`~fgsf.rl.methods.reset`,
:mod:`~fgsf.rl.methods.fgsf` and its control :mod:`~fgsf.rl.methods.gaussian` (what the two
share is :mod:`~fgsf.rl.methods.noise`), :mod:`~fgsf.rl.methods.shrink_perturb`,
:mod:`~fgsf.rl.methods.fisher_sp` and :mod:`~fgsf.rl.methods.redo`.

Methods compose: ``--method reset+fgsf`` runs both interventions, in that order, in one run
(at most one of them may perturb weights, since the ``scrub_*`` diagnostics describe one noise).
"""

from fgsf.rl.methods import registry
from fgsf.rl.methods.base import Composite, Fishers, Intervention, NoOptions, RunContext
from fgsf.rl.methods.registry import *  # noqa: F403 (the registry's API is the package's)

# The built-ins, imported in the order they register in: the thesis's.
# isort: off
from fgsf.rl.methods import reset, fgsf, gaussian, shrink_perturb, fisher_sp, redo  # noqa: F401

# isort: on

__all__ = ["Composite", "Fishers", "Intervention", "NoOptions", "RunContext"]
__all__ += registry.__all__
