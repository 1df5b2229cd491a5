"""The methods and their registry (:mod:`fgsf.rl.methods.registry`), whose API is the
package's: what a plugin imports."""

from fgsf.rl.methods import registry
from fgsf.rl.methods.base import Intervention
from fgsf.rl.methods.registry import *  # noqa: F403 (the registry's API is the package's)

__all__ = ["Intervention"]
__all__ += registry.__all__
