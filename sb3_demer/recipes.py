"""Named recipes: the settings of a whole job (how the world is rebuilt, how a policy is trained in it and how it is
checked before deployment), declared once here and used by the method classes (``DEMER(..., recipe="likelihood")``),
every task of ``train.py`` (``--recipe``) and ``train.py fit``.

=============== ===================================================================================================
``paper``       the paper's Algorithm 1 as published (the classes' defaults)
``grounded``    Algorithm 1 grounded in the logs: a likelihood term, the held-out best iterate, a warm start
``likelihood``  the same networks fitted by maximum marginal likelihood of the logs alone (no simulation)
``recommended`` the best measured end to end (see :data:`RECOMMENDED_BECAUSE`): ``likelihood`` worlds, an ensemble
                of three on bootstrap resamples, a policy warm-started as the logged one, and the certificate
=============== ===================================================================================================

.. code-block:: python

    model = DEMER(data, transition, recipe="likelihood")     # the recipe's world settings; yours win over them
    RECIPES["recommended"].describe()                         # what a recipe sets, in words
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class Recipe:
    """One named recipe.

    :param name: its name
    :param doc: what it is, in one sentence
    :param world: constructor arguments of the adversarial methods (DEMER, MAIL, GAIL) over their defaults
    :param method: the reconstruction method ``fit`` rebuilds the world with
    :param ensemble: members of the world ``fit`` rebuilds (1: one world; >= 2: an
        :class:`~sb3_demer.ensemble.Ensemble` of bootstrap resamples, whose spread the report shows and whose members
        the certificate checks the policy in)
    :param policy: how ``fit`` trains the policy (:func:`~sb3_demer.platform.train_platform_policy`): ``algo``,
        ``total_timesteps``, ``warm_start`` (start as the logged policy) and ``support_coefs``: one policy per weight
        of a penalty on the certificate's behaviour score (how far an action is from the logged policy's), the one
        with the highest certified return kept (no truth needed)
    :param certify: whether ``fit`` certifies the policy against the logged one before recommending it
        (:class:`~sb3_demer.certificate.Certifier`)
    """

    name: str
    doc: str
    world: dict[str, Any] = field(default_factory=dict)
    method: str = "DEMER"
    ensemble: int = 1
    policy: dict[str, Any] = field(default_factory=dict)
    certify: bool = True

    def world_kwargs(self, cls: type) -> dict[str, Any]:
        """The recipe's constructor arguments that method class ``cls`` takes (its ``takes_recipe_world``: SUP has
        none of the adversarial methods' settings)."""
        return dict(self.world) if getattr(cls, "takes_recipe_world", False) else {}

    def describe(self) -> str:
        """The recipe in words: its doc and every setting it makes."""
        world = ", ".join(f"{k}={v!r}" for k, v in self.world.items()) or "the paper's defaults"
        policy = ", ".join(f"{k}={v!r}" for k, v in self.policy.items())
        members = f"an ensemble of {self.ensemble}" if self.ensemble > 1 else "one world"
        return (f"{self.name}: {self.doc} World: {self.method} ({world}), {members}. Policy: {policy}. "
                f"Certificate: {'on' if self.certify else 'off'}.")


#: every recipe's policy: PPO warm-started as the logged policy, one policy per weight of a support penalty (the
#: certificate's behaviour score), the one with the highest certified return kept
_POLICY = {"algo": "PPO", "total_timesteps": 100_000, "warm_start": True, "support_coefs": (0.0, 1.0, 3.0, 10.0)}

RECIPES: dict[str, Recipe] = {r.name: r for r in (
    Recipe("paper", "Algorithm 1 of the paper as published: TRPO agents against one discriminator.",
           policy=_POLICY),
    Recipe("grounded", "Algorithm 1 grounded in the logs: 5 likelihood steps (Adam 1e-3) after every update, the "
                       "iterate with the best held-out likelihood kept (10% of the episodes), a 30-epoch warm start.",
           world={"likelihood_lr": 1e-3, "likelihood_steps": 5, "val_fraction": 0.1, "bc_warmstart_epochs": 30},
           policy=_POLICY),
    Recipe("likelihood", "DEMER's networks fitted by maximum marginal likelihood of the logs alone, with a held-out "
                         "early stop: no simulation, critic or discriminator.",
           world={"trainer": "likelihood"}, policy=_POLICY),
    Recipe("recommended", "The best measured end to end: likelihood worlds, three of them on bootstrap resamples, "
                          "policies kept near the logged one by a support penalty, the best certified one deployed "
                          "only if it beats the logged policy.",
           world={"trainer": "likelihood"}, ensemble=3, policy=_POLICY),
)}

#: the measurement ``recommended`` rests on (docs/recipes.md)
RECOMMENDED_BECAUSE = (
    "the likelihood settings are the best world measured on every world of the project and on the held-out ones "
    "(driver world: 85% of the oracle's gain against the paper's 35%, the best held-out likelihood, 8x less time; "
    "docs/likelihood.md); the ensemble is what the certificate needs to check a policy in more than one world "
    "(docs/deconfounding.md); on the example shop it certifies more of the true gain than the paper recipe in a "
    "quarter of the time (docs/recipes.md)")


def get_recipe(name: str | Recipe) -> Recipe:
    """The recipe of that name (a :class:`Recipe` is returned as it is)."""
    if isinstance(name, Recipe):
        return name
    if name not in RECIPES:
        raise ValueError(f"recipe: expected one of {sorted(RECIPES)}, found {name!r}")
    return RECIPES[name]


#: the doc of the ``recipe=`` argument :func:`takes_recipe` gives a method class
RECIPE_DOC = ("a named recipe (:data:`~sb3_demer.recipes.RECIPES`: ``\"paper\"``, ``\"grounded\"``, "
              "``\"likelihood\"``, ``\"recommended\"``) whose world settings replace these defaults where the method "
              "takes them (SUP takes none); the arguments given win over it.  The defaults are the ``paper`` recipe")


def takes_recipe(init: Callable[..., None]) -> Callable[..., None]:
    """Give a method class's ``__init__`` a ``recipe=`` argument: the recipe's world settings become the defaults,
    and every argument the caller passes wins over them."""

    @functools.wraps(init)
    def wrapper(self: Any, *args: Any, recipe: str | Recipe | None = None, **kwargs: Any) -> None:
        if recipe is not None:
            kwargs = {**get_recipe(recipe).world_kwargs(type(self)), **kwargs}
        init(self, *args, **kwargs)

    return wrapper


__all__ = ["RECIPES", "RECIPE_DOC", "RECOMMENDED_BECAUSE", "Recipe", "get_recipe", "takes_recipe"]
