"""One typed, frozen configuration per component, each validated once when it is made.

* :class:`WorldConfig` -- what a rebuilt world needs to rebuild its networks (saved with the world);
* :class:`AdversarialConfig` -- the alternating trainer of DEMER, MAIL and GAIL (Algorithm 1);
* :class:`DiscriminatorConfig` -- the compatible discriminator and its training;
* :class:`BCConfig` -- SUP's behaviour cloning;
* :class:`LikelihoodConfig` -- maximum marginal likelihood of DEMER's (MAIL's, GAIL's) networks, no simulation;
* :class:`MethodOptions` -- the adversarial methods' other constructor options (the trainer, the discriminator's and
  the likelihood trainer's settings as dicts);
* :class:`RuntimeConfig` -- where a method writes and what it uses while it trains.

Every option is declared here once, as a field with its doc (:func:`~sb3_demer.options.option`); the method
constructors' signatures and docs, the experiments' settings and ``train.py``'s flags are derived from these fields.

Also here: the method names (:data:`METHOD_NAMES`), the on-policy algorithms the trainer accepts
(:func:`resolve_algo`, :data:`ALGO_DEFAULTS`) and the one formula of an iteration's simulated steps
(:func:`iteration_steps`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import numbers
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from sb3_demer.options import check_choices, documented, load_callable, option

#: the reconstruction methods, in the order tables show them; ``sb3_demer.METHODS`` maps them to classes
METHOD_NAMES = ("DEMER", "MAIL", "GAIL", "SUP")
#: activation names accepted by ``activation_fn`` (torch.nn classes)
ACTIVATIONS = {"tanh": "Tanh", "relu": "ReLU", "elu": "ELU"}
#: reward forms of the discriminator (see :func:`sb3_demer.discriminator.reward_from_logits`)
REWARD_FORMS = ("softplus", "logit")
#: Algorithm defaults on top of SB3's, per algorithm name; ``agent_kwargs`` overrides them.
ALGO_DEFAULTS: dict[str, dict[str, Any]] = {
    "TRPO": {"gamma": 0.99, "gae_lambda": 0.95, "target_kl": 0.01, "n_critic_updates": 10},
    "PPO": {"gamma": 0.99, "gae_lambda": 0.95, "n_epochs": 10, "learning_rate": 3e-4},
}


def _integer(name: str, value: Any, minimum: int) -> int:
    """``value`` as an ``int`` if it is a whole number >= ``minimum`` (numpy integers too), else a clear error."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        raise ValueError(f"{name}: expected an integer >= {minimum}, found {value!r}")
    return int(value)


def _non_negative(name: str, value: Any) -> float:
    """``value`` as a ``float`` if it is a finite number >= 0, else a clear error naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not (math.isfinite(value) and value >= 0):
        raise ValueError(f"{name}: expected a finite value >= 0, found {value!r}")
    return float(value)


def _arch(name: str, arch: Any, allow_none: bool = True) -> tuple[int, ...] | None:
    if arch is None and allow_none:
        return None
    try:
        sizes = tuple(int(h) for h in arch)
    except (TypeError, ValueError):
        sizes = ()
    if not sizes or any(h < 1 for h in sizes):
        raise ValueError(f"{name}: expected a non-empty list of positive layer sizes, found {arch!r}")
    return sizes


def check_reward_form(form: str) -> None:
    """Refuse a reward form other than :data:`REWARD_FORMS`, naming the field."""
    if form not in REWARD_FORMS:
        raise ValueError(f"reward_form: expected one of {REWARD_FORMS}, found {form!r}")


#: how ``pi_b`` reads the platform's action (``WorldConfig.action_effect``)
ACTION_EFFECTS = ("mlp", "linear", "additive", "factored", "mapped")
#: where ``action_effect="additive"`` bends each column's effect: its logged mean and one standard deviation either
#: side (the columns are normalised to the logs' mean and spread before ``pi_b`` reads them)
ADDITIVE_KNOTS = (-1.0, 0.0, 1.0)
#: the action effects in which ``pi_b`` is linear in (a basis of) the columns of ``a_A`` (and ``linear_obs``)
LINEAR_EFFECTS = ("linear", "additive", "factored", "mapped")
#: how a response linear in the action reads the hidden state (``WorldConfig.hidden_effect``)
HIDDEN_EFFECTS = ("any", "centred")
#: what the hidden agent's next state depends on (``WorldConfig.hidden_transition``)
HIDDEN_TRANSITIONS = ("observed", "exogenous")
#: which observation columns ``pi_h`` and ``pi_b`` read (``WorldConfig.response_obs``)
RESPONSE_OBS = ("all", "exogenous")
#: where a simulated episode's kept hidden state comes from (``WorldConfig.start_latents``)
START_LATENTS = ("prior", "posterior")

#: how a DEMER, MAIL or GAIL world is trained: Algorithm 1, or maximum marginal likelihood alone
TRAINERS = ("adversarial", "likelihood")


class _Config:
    """JSON round trip shared by the configurations (values JSON cannot hold are kept as their ``repr``)."""

    def to_dict(self) -> dict[str, Any]:
        return json.loads(json.dumps(dataclasses.asdict(self), default=repr))  # type: ignore[call-overload]

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> Any:
        names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
        unknown = sorted(set(values) - names)
        if unknown:
            raise ValueError(f"{cls.__name__}: unknown setting(s) {unknown}, expected some of {sorted(names)}")
        return cls(**values)

    def differing(self, other: _Config) -> list[str]:
        """Names of the settings whose values differ from ``other``'s (compared as saved)."""
        a, b = self.to_dict(), other.to_dict()
        return sorted(k for k in a if a[k] != b.get(k))


#: ``train.py``'s help groups of the training options every experiment takes (:func:`~sb3_demer.options.option`)
GROUNDING = "likelihood grounding (adversarial methods; off by default)"
MORE = "more training options (adversarial methods; off by default)"


@documented
@dataclass(frozen=True)
class WorldConfig(_Config):
    """The networks of a rebuilt world: what :meth:`~sb3_demer.world.ReconstructedWorld.load` rebuilds."""

    method: str = option("DEMER", "the method that trained it (``\"DEMER\"``, ``\"MAIL\"``, ``\"GAIL\"``, ``\"SUP\"``)")
    hidden_dim: int = option(0, "dimension of the hidden action ``a_H`` (``0``: no confounder)")
    net_arch: tuple[int, ...] = option((64, 64), "hidden layers of ``pi_a``, ``pi_h``, ``pi_b`` and of the critics "
                                                 "(paper: ``[64, 64]``)")
    joint_net_arch: tuple[int, ...] | None = option(None, "hidden layers of ``pi_b`` (``None``: ``net_arch``)")
    activation_fn: str = option("tanh", "activation of all networks: ``\"tanh\"`` (paper), ``\"relu\"`` or "
                                        "``\"elu\"``")
    policy_kwargs: dict[str, Any] = option(doc="extra ``policy_kwargs`` of the policies (e.g. ``log_std_init``)",
                                           factory=dict)
    learn_platform: bool = option(True, "learn the platform policy ``pi_a`` (``False``: replay the logged ``a_A``, as "
                                        "GAIL does)")
    act_b_margin: float = option(0.0, "widen ``a_B``'s action box beyond the logged range by this fraction of the "
                                      "range on each side (``0``: the logged range).  A response often logged exactly "
                                      "at the edge of its range (a saturated rule) otherwise sits where the joint "
                                      "policy's samples are clipped; keep ``0`` where the range is physical (counts, "
                                      "hours)", minimum=0)
    act_a_margin: float = option(0.0, "widen ``pi_a``'s action box while it trains by this fraction of the logged "
                                      "range of ``a_A`` on each side (a program often logged exactly at an edge, such "
                                      "as a clipped target, sits where its samples are clipped); its predictions stay "
                                      "within the logged range", cli=MORE, minimum=0)
    hidden_memory: bool = option(False, "beyond the paper: ``pi_h`` also observes its own previous hidden action "
                                        "(``a_H`` at ``t - 1``, zero at an episode's first step), so the rebuilt world "
                                        "carries a latent state through time (a promotion that lasts days, boredom "
                                        "that builds up).  The simulators keep it per trajectory; the likelihood term, "
                                        "the warm start and model selection then use the episodes' likelihood (a "
                                        "particle filter); predictions keep it per row (``start_episodes``).  Needs "
                                        "``hidden_dim > 0``; DEMER only")
    deconfound: bool = option(False, "beyond the paper, for logs whose platform policy read what the logs don't: the "
                                     "hidden state confounds both sides: it is drawn before the platform acts "
                                     "(``pi_h(o_A, m)``, without ``a_A``), the model of the logged platform policy "
                                     "reads it (``pi_a(a_A | o_A, a_H)``) and ``pi_b`` responds to it.  A new platform "
                                     "policy in the rebuilt world acts on ``o_A`` alone, so its actions carry no "
                                     "information about the hidden state, as in the real world.  Needs "
                                     "``hidden_memory`` and the likelihood trainer; DEMER only "
                                     "(docs/deconfounding.md)")

    episode_latent: int | bool = option(0, "beyond the paper, with ``hidden_memory``: how many of ``a_H``'s "
                                           "dimensions (its first ones) ``pi_h`` draws at an episode's first step "
                                           "only and keeps for the whole episode (a user's taste, a driver's type); "
                                           "the others it draws afresh at every step (a mood).  A kept dimension "
                                           "cannot be drawn afresh to explain one step: in a deconfounding world it "
                                           "must account for the logged policy's targeting over the whole episode "
                                           "(docs/deconfounding.md).  The likelihood is then an importance-weighted "
                                           "bound per episode (no resampling), the proposal of the kept dimensions "
                                           "seeing all the episode's steps (``LikelihoodConfig.posterior``).  "
                                           "``True``: every dimension; 0: none")
    hidden_types: int = option(0, "beyond the paper, with ``hidden_memory``: the hidden state is one of this many "
                                  "types (a user's taste among a few, a driver's kind): ``a_H`` is the type's "
                                  "one-hot code, drawn from ``pi_h(o_A, m)``'s categorical distribution, at an "
                                  "episode's first step from ``pi_h(o_A)`` and later from the previous type (a chain "
                                  "of types that persists as long as ``pi_h`` learns; with ``episode_latent=True`` "
                                  "the first type is kept for the episode).  The likelihood sums over the types, "
                                  "exactly (the forward algorithm of a hidden Markov model): no particles, no "
                                  "learned posterior (docs/deconfounding.md).  ``hidden_dim`` is this number.  Needs "
                                  "the likelihood trainer; 0: a Gaussian ``a_H``", minimum=0)
    hidden_transition: str = option("observed", "beyond the paper, with ``hidden_memory``: what ``pi_h`` reads: "
                                                "``\"observed\"``, the observation (the columns ``response_obs`` "
                                                "leaves) and its memory; ``\"exogenous\"``, its memory alone (its "
                                                "previous hidden action or type).  The hidden state then evolves by "
                                                "itself: a user's interest moves whatever the platform shows, and a "
                                                "policy trained in the world cannot steer it through the observation's "
                                                "columns it controls (its own past actions' traces).  Measured on the "
                                                "recommender with a chain of types, it does not keep a free search "
                                                "from worlds that pay without bound: that comes from states the logs "
                                                "never held (docs/deconfounding.md)", choices=HIDDEN_TRANSITIONS)
    platform_components: int = option(1, "beyond the paper, in a deconfounding world: the model of the logged "
                                         "platform policy ``pi_a(a_A | o_A, a_H)`` is a mixture of this many "
                                         "diagonal Gaussians whose weights, means and spreads read its input "
                                         "(:class:`~sb3_demer.mixture.MixturePolicy`), so a logged policy that aims "
                                         "at the hidden state at some steps and explores at the others is one of "
                                         "its members; one Gaussian cannot be both, and a world whose logged policy "
                                         "cannot replay the logs fails ``Certifier(on_confounded=\"check\")``.  "
                                         "Measured, it does not deconfound: which component acts is a latent drawn "
                                         "afresh at every step, which can explain the aim instead of the kept "
                                         "hidden state (docs/deconfounding.md).  1: one Gaussian (SB3's).  Needs "
                                         "``deconfound``", minimum=1)
    action_effect: str = option("mlp", "how ``pi_b`` reads the platform's action ``a_A``: ``\"mlp\"``, with the rest "
                                       "of its input (any function); ``\"linear\"``, beyond the paper: its logits "
                                       "(or Gaussian mean) are ``c + W a_A``, intercept and coefficients any function "
                                       "of ``o_A`` and ``a_H`` (a varying-coefficient model, "
                                       ":class:`~sb3_demer.policies.VaryingCoefficients`).  Where the logged policy "
                                       "aimed some actions at a hidden state, a network of ``a_A`` learns that a kind "
                                       "of action (a focused slate, whatever its topic) earns the response; a response "
                                       "linear in ``a_A`` cannot express that kind apart from its coordinates, so "
                                       "each coordinate's effect is learned from all the logged actions, the exploring "
                                       "ones included; ``\"additive\"``: ``c + W f(a_A)``, ``f`` each coordinate "
                                       "and its hinges at its logged mean and one standard deviation either side "
                                       "(:data:`ADDITIVE_KNOTS`), so the effect is a sum of one piecewise-linear "
                                       "function per coordinate.  Where the logs explored each coordinate over its "
                                       "range, every such function is fitted where the logs are, corners of the "
                                       "action box included, whereas a slope fitted in the bulk misses a curved "
                                       "effect there; ``\"factored\"``: ``c + W <a_A, g(a_A)>``, ``g`` a network "
                                       "of ``a_A`` alone with ``a_A``'s width and ``joint_arch``'s layers, shared by "
                                       "every state and hidden state, so the effect can be an interaction of the "
                                       "coordinates (a slate's share of a topic depends on every score), which an "
                                       "additive one cannot be, while what the hidden state changes is only the "
                                       "weights; ``\"mapped\"``: ``c + W map(a_A)``, ``map`` a known function of the "
                                       "raw action that the user names (``action_map``), such as the slate's shares "
                                       "that the platform's own ranking computes from its scores: the response is "
                                       "linear in what the user was shown (docs/deconfounding.md)",
                                choices=ACTION_EFFECTS)
    action_map: str = option("", "with ``action_effect=\"mapped\"``, beyond the paper: ``MODULE:NAME`` (a module "
                                 "path or a ``.py`` file) of a function of the raw platform actions, a torch tensor "
                                 "``(n, act_a_dim)``, returning a tensor ``(n, m)`` that ``pi_b`` is linear in, in "
                                 "place of ``a_A`` (e.g. ``sb3_demer.worlds.recommender:slate_shares``).  It is "
                                 "code the platform owns, not a model: saved worlds store the name and import it "
                                 "again on load.  Empty: none")
    linear_obs: int = option(0, "beyond the paper, with ``action_effect`` one of :data:`LINEAR_EFFECTS`: the "
                                "last this many columns of ``o_A`` enter ``pi_b`` as ``a_A`` does, ``c + W <z, a_A>`` "
                                "with ``z`` those columns, and the body that gives ``c`` and ``W`` does not read "
                                "them.  For columns the platform's actions build, such as "
                                ":class:`~sb3_demer.action_trace.ActionTrace`'s traces: a network of them is any "
                                "function, which a policy that builds histories the logs never hold can exploit, "
                                "while a linear effect extrapolates by its slope (docs/deconfounding.md).  0: none",
                             minimum=0)
    hidden_effect: str = option("any", "beyond the paper, with ``action_effect`` one of :data:`LINEAR_EFFECTS` and a "
                                       "hidden confounder: how ``pi_b``'s intercept and coefficients read ``a_H``: "
                                       "``\"any\"``, one network of ``<o_A, a_H>``; ``\"centred\"``, an action "
                                       "part that reads ``o_A`` alone plus a hidden part, features of ``a_H`` less "
                                       "their mean over the hidden states drawn (a batch's in training, a running "
                                       "mean saved with the weights in simulation) scaled by a function of ``o_A``, "
                                       "``body(o_A) + (1 + s(o_A)) (g(a_H) - mean g)`` "
                                       "(:class:`~sb3_demer.policies.VaryingCoefficients`).  The hidden part "
                                       "then averages to nothing over the users: the slate's average effect is the "
                                       "action part's, and the hidden part says only how users differ from it.  "
                                       "With ``LikelihoodConfig(response_steps=\"pinned\")`` the aimed steps' "
                                       "gradient reaches the hidden part as well as the hidden state, so those "
                                       "steps can teach how strongly users differ but not that an aimed-looking "
                                       "slate pays for everyone (docs/deconfounding.md)", choices=HIDDEN_EFFECTS)
    response_obs: str = option("all", "which observation columns the hidden agent ``pi_h`` and the response "
                                      "``pi_b`` read: ``\"all\"``; ``\"exogenous\"``, beyond the paper, with "
                                      "``hidden_memory``: only those the transition computes without the responses "
                                      "(found by probing it on the logs before training, "
                                      ":func:`~sb3_demer.exogenous.endogenous_columns`).  Where the observation holds "
                                      "the responses' history, a response that reads it learns that past responses "
                                      "predict the next, which in simulation feeds on itself (a chance click raises "
                                      "the next ones); with this the past responses act only through the hidden "
                                      "state they are evidence of.  It assumes they do not cause the next responses "
                                      "themselves.  The model of the logged policy still reads the whole observation "
                                      "(docs/deconfounding.md)", choices=RESPONSE_OBS)
    start_latents: str = option("prior", "beyond the paper, with ``episode_latent``: where a simulated episode's "
                                         "kept hidden state comes from: ``\"prior\"``, ``pi_h``'s draw at the first "
                                         "step; ``\"posterior\"``, the hidden noise of a logged episode drawn from "
                                         "its posterior given that whole episode (importance resampling of the "
                                         "filter's particles after training, :mod:`sb3_demer.start_latents`), so "
                                         "that every simulated user is one the logs explain.  The likelihood trains "
                                         "the response only where some logged episode puts weight, and a prior draw "
                                         "that explains none responds as no logged user does (measured: a few "
                                         "sessions in a hundred click nearly everything).  Needs the likelihood "
                                         "trainer and a Gaussian ``a_H`` (docs/deconfounding.md)",
                                choices=START_LATENTS)
    latent_switch: float | str = option(0.0, "beyond the paper, with ``start_latents=\"posterior\"``: the "
                                             "probability per step that a user's kept hidden state switches to "
                                             "another user's (an interest that moves within a session; it lasts "
                                             "``1 / latent_switch`` steps on average).  The networks are fitted with "
                                             "the state kept (the importance-weighted bound, whose gradient reaches "
                                             "the first step's draw; fitted with the switches they explained the "
                                             "logged users worse, measured); the switches enter the posterior draws of the "
                                             "logged users' paths (a particle filter, resampled at every step), the "
                                             "likelihood reported and the simulation, where a switch takes one of "
                                             "the logged users' first states.  ``\"auto\"``: the rate estimated "
                                             "from the training logs after training, the share of steps at which "
                                             "the logged users' posterior paths switch, by Monte-Carlo EM "
                                             "(:func:`~sb3_demer.start_latents.estimate_switch_rate`).  What "
                                             "identifies the hidden state is its persistence "
                                             "(docs/deconfounding.md).  0: kept for the whole episode")

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden_dim", _integer("hidden_dim", self.hidden_dim, 0))
        object.__setattr__(self, "hidden_types", _integer("hidden_types", self.hidden_types, 0))
        if self.hidden_types:
            self._check_types()
        if isinstance(self.episode_latent, bool):  # True: every dimension of a_H
            object.__setattr__(self, "episode_latent", self.hidden_dim if self.episode_latent else 0)
        object.__setattr__(self, "episode_latent", _integer("episode_latent", self.episode_latent, 0))
        object.__setattr__(self, "platform_components", _integer("platform_components", self.platform_components, 1))
        for name in ("hidden_memory", "deconfound"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name}: expected True or False, found {getattr(self, name)!r}")
        if self.hidden_memory and self.hidden_dim == 0:
            raise ValueError("hidden_memory: a hidden memory needs a hidden confounder, found hidden_dim = 0")
        if self.episode_latent and not self.hidden_memory:
            raise ValueError("episode_latent: a hidden state kept for the whole episode is carried in the hidden "
                             f"memory: it needs hidden_memory=True, found episode_latent={self.episode_latent}")
        if self.episode_latent > self.hidden_dim:  # a hidden memory has hidden_dim > 0 (above)
            raise ValueError(f"episode_latent: expected at most hidden_dim = {self.hidden_dim} kept dimensions, found "
                             f"{self.episode_latent}")
        if self.deconfound and not (self.hidden_memory and self.learn_platform):
            raise ValueError("deconfound: a hidden state that both the logged platform policy and the response read "
                             "is identified by its persistence over an episode: it needs hidden_memory=True and a "
                             f"learned platform policy, found hidden_memory={self.hidden_memory}, "
                             f"learn_platform={self.learn_platform}")
        if self.platform_components > 1 and not self.deconfound:
            raise ValueError("platform_components: a mixture models the logged platform policy of a deconfounding "
                             "world (fitted by likelihood; TRPO's platform agent needs one Gaussian): it needs "
                             f"deconfound=True, found platform_components={self.platform_components}")
        object.__setattr__(self, "net_arch", _arch("net_arch", self.net_arch, allow_none=False))
        object.__setattr__(self, "joint_net_arch", _arch("joint_net_arch", self.joint_net_arch))
        check_choices(self)  # action_effect, response_obs, start_latents, hidden_transition
        object.__setattr__(self, "linear_obs", _integer("linear_obs", self.linear_obs, 0))
        if self.linear_obs and self.action_effect not in LINEAR_EFFECTS:
            raise ValueError(f"linear_obs: observation columns read linearly beside the action need a response linear "
                             f"in it: expected action_effect in {LINEAR_EFFECTS}, found {self.action_effect!r}")
        if self.hidden_effect == "centred" and not (self.action_effect in LINEAR_EFFECTS and self.hidden_dim):
            raise ValueError(f"hidden_effect: a centred hidden part of a response's coefficients needs a response "
                             f"linear in the action and a hidden state: expected action_effect in {LINEAR_EFFECTS} "
                             f"and hidden_dim > 0, found action_effect={self.action_effect!r}, hidden_dim="
                             f"{self.hidden_dim}")
        if (self.action_effect == "mapped") != bool(self.action_map):
            raise ValueError(f"action_map: a response linear in a known map of the action needs both: expected "
                             f"action_effect='mapped' with action_map='MODULE:NAME', found action_effect="
                             f"{self.action_effect!r} and action_map={self.action_map!r}")
        if self.action_map:
            load_callable(self.action_map, "action_map")
        if self.hidden_transition == "exogenous" and not self.hidden_memory:
            raise ValueError("hidden_transition: a hidden state that evolves by itself reads its own previous state: "
                             "expected hidden_memory=True, found hidden_memory=False")
        if self.response_obs == "exogenous" and not self.hidden_memory:
            raise ValueError("response_obs: a response that does not read the responses' history needs a hidden state "
                             "that carries what it tells: expected hidden_memory=True, found hidden_memory=False")
        if self.start_latents == "posterior" and not (self.episode_latent and not self.hidden_types):
            raise ValueError("start_latents: a posterior draw of a logged episode's hidden state needs a Gaussian "
                             "hidden state kept for the episode: expected episode_latent > 0 and hidden_types = 0, "
                             f"found episode_latent={self.episode_latent}, hidden_types={self.hidden_types}")
        if isinstance(self.latent_switch, str) and self.latent_switch != "auto":
            raise ValueError(f"latent_switch: expected a probability per step in [0, 1) or 'auto', found "
                             f"{self.latent_switch!r}")
        if self.latent_switch != "auto":
            object.__setattr__(self, "latent_switch", _non_negative("latent_switch", self.latent_switch))
        if self.latent_switch and not (self.episode_latent and not self.hidden_types):
            raise ValueError("latent_switch: a kept hidden state that may switch needs a Gaussian hidden state kept "
                             "for the episode: expected episode_latent > 0 and hidden_types = 0, found episode_latent="
                             f"{self.episode_latent}, hidden_types={self.hidden_types}")
        if self.latent_switch and self.start_latents != "posterior":
            raise ValueError("latent_switch: a simulated switch takes a logged user's first state, drawn from the "
                             f"posterior: expected start_latents='posterior', found {self.start_latents!r}")
        if self.latent_switch != "auto" and self.latent_switch >= 1.0:
            raise ValueError(f"latent_switch: expected a probability per step in [0, 1) or 'auto', found "
                             f"{self.latent_switch}")
        if self.activation_fn not in ACTIVATIONS:
            raise ValueError(f"activation_fn: expected one of {sorted(ACTIVATIONS)}, found {self.activation_fn!r}")
        if not isinstance(self.policy_kwargs, dict):
            raise TypeError(f"policy_kwargs: expected a dict, found {type(self.policy_kwargs).__name__}")
        object.__setattr__(self, "policy_kwargs", dict(self.policy_kwargs))
        for name in ("act_b_margin", "act_a_margin"):
            object.__setattr__(self, name, _non_negative(name, getattr(self, name)))

    def _check_types(self) -> None:
        """``hidden_types``: a one-hot ``a_H`` of that width, carried in the hidden memory (kept whole, or not)."""
        k = self.hidden_types
        if k < 2:
            raise ValueError(f"hidden_types: expected 0 (a Gaussian a_H) or at least 2 types, found {k}")
        if not self.hidden_memory:
            raise ValueError("hidden_types: the type is carried from step to step in the hidden memory: it needs "
                             f"hidden_memory=True, found hidden_types={k}")
        if self.hidden_dim != k:
            raise ValueError(f"hidden_dim: a_H is the type's one-hot code: expected hidden_dim = hidden_types = {k}, "
                             f"found {self.hidden_dim}")
        if not (isinstance(self.episode_latent, bool) or self.episode_latent in (0, k)):
            raise ValueError(f"episode_latent: the type is kept whole or not at all: expected True, False, 0 or {k} "
                             f"(hidden_types), found {self.episode_latent}")
        object.__setattr__(self, "episode_latent", k if self.episode_latent else 0)

    @property
    def memory_dim(self) -> int:
        """Width of the hidden memory in ``pi_hb``'s observation: ``a_H`` at ``t - 1`` and a flag that is 0 at an
        episode's first step (0 without memory)."""
        return self.hidden_dim + 1 if self.hidden_memory else 0

    @property
    def joint_arch(self) -> tuple[int, ...]:
        """Hidden layers of ``pi_b``."""
        return self.joint_net_arch or self.net_arch


@documented
@dataclass(frozen=True)
class AdversarialConfig(_Config):
    """The alternating trainer (Algorithm 1): the agents' algorithm and the simulation budget per step."""

    algo: str = option("TRPO", "SB3 on-policy algorithm of every learning agent: ``\"TRPO\"`` (paper), ``\"PPO\"``, "
                               "``\"A2C\"`` or any ``OnPolicyAlgorithm`` class")
    n_envs: int = option(200, "``N``, trajectories simulated per generator step and agent", minimum=1)
    n_generator_steps: int = option(3, "``K``, generator steps per discriminator step", minimum=1)
    agent_kwargs: dict[str, Any] = option(doc="passed to the SB3 algorithm of every agent (over "
                                              ":data:`~sb3_demer.config.ALGO_DEFAULTS`)", factory=dict)
    bc_warmstart_epochs: int = option(0, "epochs of maximum (marginal) likelihood of the agents' actors before "
                                         "adversarial training (0: none)", cli=GROUNDING, flag="--bc-warmstart",
                                      minimum=0)
    seed: int | None = option(None, "seed of everything (agents, simulators, discriminator, the likelihood trainer)")
    likelihood_lr: float = option(0.0, "beyond the paper, off by default: the weight (Adam step size) of a likelihood "
                                       "term that grounds every agent in the logs, ``likelihood_steps`` steps on the "
                                       "logged data's negative marginal log-likelihood after each policy update (0: "
                                       "the paper's plain algorithm; :mod:`sb3_demer.training.likelihood`)",
                                  cli=GROUNDING, minimum=0)
    likelihood_steps: int = option(1, "Adam steps of the likelihood term after each policy update", cli=GROUNDING,
                                   minimum=1)
    likelihood_batch_size: int = option(512, "logged samples per step of the likelihood term (and per minibatch of "
                                             "the likelihood trainer)", minimum=1)
    likelihood_samples: int = option(16, "Monte-Carlo draws of the hidden noise per sample in the marginal "
                                         "likelihood (warm start, likelihood term, model selection, the likelihood "
                                         "trainer)", minimum=1)
    val_fraction: float = option(0.0, "beyond the paper: hold out this share of the training episodes and end "
                                      "``learn`` on the iterate whose marginal likelihood on them was best, measured "
                                      "every ``select_every`` iterations, as SUP does (0: no hold-out, the last "
                                      "iterate; the likelihood trainer: 0 means 0.1)", cli=GROUNDING, minimum=0)
    select_every: int = option(5, "iterations between those model-selection measurements", minimum=1)
    adversarial_updates: bool = option(True, "the agents' policy-gradient updates on the discriminator's reward "
                                             "(``False`` with ``likelihood_lr > 0``: the likelihood term alone inside "
                                             "Algorithm 1, everything else unchanged; an ablation)", cli=GROUNDING)
    platform_min_std: float = option(0.0, "beyond the paper: a floor on ``pi_a``'s standard deviation (normalised "
                                          "units), put back after every update, so that the response agent keeps "
                                          "training on programs as varied as the logged ones (0: none)", cli=MORE,
                                     minimum=0)
    replay_fraction: float = option(0.0, "beyond the paper: share of the response agent's trajectories whose platform "
                                         "actions are replayed from the logged episode they started from instead of "
                                         "drawn from ``pi_a`` (0: none; GAIL replays all)", cli=MORE, minimum=0)
    random_starts: bool = option(False, "beyond the paper: simulated trajectories start at a uniformly drawn step of "
                                        "a logged episode (the rest of it) instead of at its first step", cli=MORE)
    terminal_at_end: bool = option(False, "a simulated trajectory's last step is terminal (no value bootstrap), for "
                                          "logs whose episodes really end there; by default the end is a time limit",
                                   cli=MORE)

    def __post_init__(self) -> None:
        for name, minimum in (("n_envs", 1), ("n_generator_steps", 1), ("bc_warmstart_epochs", 0),
                              ("likelihood_steps", 1), ("likelihood_batch_size", 1), ("likelihood_samples", 1),
                              ("select_every", 1)):
            object.__setattr__(self, name, _integer(name, getattr(self, name), minimum))
        if not (isinstance(self.likelihood_lr, int | float) and math.isfinite(self.likelihood_lr)
                and self.likelihood_lr >= 0):
            raise ValueError(f"likelihood_lr: expected a finite value >= 0, found {self.likelihood_lr!r}")
        if not (isinstance(self.val_fraction, int | float) and 0.0 <= self.val_fraction < 1.0):
            raise ValueError(f"val_fraction: expected a value in [0, 1), found {self.val_fraction!r}")
        if not self.adversarial_updates and self.likelihood_lr == 0:
            raise ValueError("adversarial_updates: False leaves nothing to train the agents; set likelihood_lr > 0 "
                             "(the likelihood term alone) or keep the adversarial updates")
        if not isinstance(self.agent_kwargs, dict):
            raise TypeError(f"agent_kwargs: expected a dict, found {type(self.agent_kwargs).__name__}")
        object.__setattr__(self, "agent_kwargs", dict(self.agent_kwargs))
        object.__setattr__(self, "platform_min_std", _non_negative("platform_min_std", self.platform_min_std))
        fraction = _non_negative("replay_fraction", self.replay_fraction)
        if fraction > 1:
            raise ValueError(f"replay_fraction: expected a share in [0, 1], found {self.replay_fraction!r}")
        object.__setattr__(self, "replay_fraction", fraction)


@documented
@dataclass(frozen=True)
class DiscriminatorConfig(_Config):
    """The compatible discriminator (paper §3.2) and its step of Algorithm 1."""

    net_arch: tuple[int, ...] | None = option(None, "hidden layers of the discriminator (``None``: the world's "
                                                    "``net_arch``, as the paper)")
    n_updates: int = option(20, "gradient steps per task per discriminator step", minimum=1)
    batch_size: int = option(512, "generated (and as many real) samples per gradient step", minimum=1)
    learning_rate: float = option(1e-3, "Adam learning rate of the discriminator", minimum=0)
    max_logit: float = option(20.0, "the logit is clamped to ``[-max_logit, max_logit]`` before the reward (bounded "
                                    "rewards)", minimum=0)
    reward_form: str = option("softplus", "the discriminator's reward: ``\"softplus\"`` (paper: ``-log(1 - D)``) or "
                                          "``\"logit\"`` (``log D - log(1 - D)``)", choices=REWARD_FORMS)
    gradient_penalty: float = option(0.0, "weight of a gradient penalty, ``(||grad_x D(x)|| - 1)^2`` at random "
                                          "interpolations of real and generated samples (WGAN-GP's form, as DAC, "
                                          "Kostrikov et al. 2019, uses it for adversarial imitation): a Lipschitz "
                                          "control that keeps ``D``'s reward smooth (0: none, the paper)", cli=MORE,
                                     minimum=0)
    all_rollouts: bool = option(False, "draw the discriminator's generated minibatches from all ``K`` rollouts since "
                                       "its last step (``False``: the last rollout only, the paper's Algorithm 1)",
                                cli=MORE, name="disc_all_rollouts")
    absorbing: bool = option(False, "for a transition that states where episodes end (``transition.terminal``): "
                                    "every episode, logged or simulated, that ends before the longest logged length "
                                    "is padded with an *absorbing state* up to that length (DAC's remedy, Kostrikov "
                                    "et al. 2019, for the survival bias of a positive reward); ``D`` learns to tell "
                                    "real from generated absorbing steps, and an agent whose trajectory ends receives "
                                    "the discounted reward of the absorbing steps it will not live (``False``: the "
                                    "paper)")

    def __post_init__(self) -> None:
        object.__setattr__(self, "net_arch", _arch("disc_net_arch", self.net_arch))
        object.__setattr__(self, "gradient_penalty", _non_negative("gradient_penalty", self.gradient_penalty))
        for name in ("n_updates", "batch_size"):
            object.__setattr__(self, name, _integer(name, getattr(self, name), 1))
        for name in ("learning_rate", "max_logit"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name}: expected a finite value > 0, found {value!r}")
        check_reward_form(self.reward_form)


#: which logged steps a response is fitted on (``response_steps``)
RESPONSE_STEPS = ("all", "unaimed", "pinned", "deviation")


@dataclass(frozen=True)
class _ResponseSteps:
    """The option both likelihood fits share: which logged steps the response learns from."""

    response_steps: str = option("all", "which logged steps the response ``pi_b`` is fitted on: ``\"all\"``; "
                                        "``\"unaimed\"``, beyond the paper, for logs whose platform policy aimed "
                                        "some actions at what the logs don't hold: only the steps whose action tells "
                                        "no more about the episode's other responses than the observation does "
                                        "(:func:`~sb3_demer.aimed.find_aimed_actions`, before training), where the "
                                        "logged action is independent of the hidden state and the response shown is "
                                        "the action's own effect; at the aimed steps a hidden state still reads the "
                                        "platform's action, not the response.  Pair it with "
                                        "``WorldConfig(action_effect=\"linear\")``, which extrapolates to the "
                                        "aimed region linearly; ``\"pinned\"``, for a world with a hidden memory "
                                        "(``LikelihoodConfig`` only): every step's response is evidence, but at the "
                                        "aimed steps its gradient reaches the hidden state alone, not the response's "
                                        "own parameters, so the unaimed steps pin what the action does and the aimed "
                                        "steps' responses tell only who the user is (docs/deconfounding.md); "
                                        "``\"deviation\"``, likewise, with a kept hidden state "
                                        "(``WorldConfig.episode_latent``) and a Bernoulli or Gaussian response: at "
                                        "the aimed steps the gradient also reaches the response's parameters, as the "
                                        "gradient of the user's response less the mean response of new users at "
                                        "that step (``centre_draws`` of them): a change that moves every user alike "
                                        "gets none of it, so the aimed steps are meant to teach how users differ "
                                        "and the unaimed steps what the action does on average (the step can "
                                        "still move that mean; docs/deconfounding.md)",
                                        choices=RESPONSE_STEPS)

    def _check_response_steps(self) -> None:
        if self.response_steps not in RESPONSE_STEPS:
            raise ValueError(f"response_steps: expected one of {RESPONSE_STEPS}, found {self.response_steps!r}")


@documented
@dataclass(frozen=True)
class BCConfig(_ResponseSteps, _Config):
    """Behaviour cloning of the response (SUP): maximum likelihood with a held-out early stop."""

    val_fraction: float = option(0.1, "share of the training episodes held out for early stopping")
    patience: int = option(10, "epochs without held-out improvement before stopping", minimum=1)
    batch_size: int = option(256, "minibatch size", minimum=1)
    learning_rate: float = option(1e-3, "Adam learning rate", minimum=0)
    seed: int | None = option(None, "seed of the split, the minibatches and the networks")

    def __post_init__(self) -> None:
        if not 0.0 < self.val_fraction < 1.0:
            raise ValueError(f"val_fraction: expected a value in (0, 1), found {self.val_fraction}")
        for name in ("patience", "batch_size"):
            object.__setattr__(self, name, _integer(name, getattr(self, name), 1))
        if not self.learning_rate > 0:
            raise ValueError(f"learning_rate: expected > 0, found {self.learning_rate}")
        self._check_response_steps()
        if self.response_steps in ("pinned", "deviation"):
            raise ValueError(f"response_steps: {self.response_steps!r} leaves the aimed steps' responses to a hidden "
                             f"state, which SUP has none of; found response_steps={self.response_steps!r}, expected "
                             f"'all' or 'unaimed'")


@documented
@dataclass(frozen=True)
class LikelihoodConfig(_ResponseSteps, _Config):
    """Fitting a world's networks by maximum marginal likelihood of the logs, no simulation
    (:class:`~sb3_demer.training.likelihood_trainer.LikelihoodTrainer`, ``trainer="likelihood"``)."""

    val_fraction: float = option(0.1, "share of the training episodes held out; each network keeps its parameters "
                                      "with the best held-out likelihood")
    patience: int = option(6, "epochs without held-out improvement before a network stops training (all stopped: "
                              "``learn`` ends)", minimum=1)
    batch_size: int = option(512, "logged steps per minibatch (with a hidden memory: whole episodes holding about as "
                                  "many)", minimum=1)
    learning_rate: float = option(1e-2, "Adam learning rate", minimum=0)
    n_samples: int = option(16, "Monte-Carlo draws of the hidden noise per logged step (particles per episode with a "
                                "hidden memory), in training and in the held-out score", minimum=1)
    lr_decay: float = option(0.3, "a network's learning rate is multiplied by this after ``lr_patience`` epochs "
                                  "without held-out improvement (torch's ``ReduceLROnPlateau``; ``1``: constant)")
    lr_patience: int = option(2, "epochs without held-out improvement before the learning rate decays", minimum=0)
    posterior: bool | None = option(None, "the hidden action's draws come from a learned posterior "
                                          "``q(a_H | o_A, a_A, a_B, m)`` trained with the networks "
                                          "(:mod:`sb3_demer.training.posterior`) instead of from ``pi_h``, each "
                                          "weighed by ``pi_h``'s density over ``q``'s: with a hidden memory the "
                                          "particle filter's proposal, without one the importance-weighted bound "
                                          "(IWAE) of each step's marginal likelihood; the world still simulates "
                                          "with ``pi_h``.  ``None`` (the default): on for a "
                                          "deconfounding world (``WorldConfig.deconfound``), where it is what makes "
                                          "the hidden state carry what the logged policy read "
                                          "(docs/deconfounding.md), off otherwise")
    aimed_component: bool = option(False, "with ``response_steps=\"unaimed\"`` (``\"pinned\"``, "
                                          "``\"deviation\"``) and a mixture of two Gaussians as the "
                                          "deconfounding world's model of the logged policy "
                                          "(``WorldConfig.platform_components=2``): the detector's flags name each "
                                          "logged step's component, the second (the narrower at the start) for the "
                                          "aimed steps and the first for the others, and ``pi_a`` is fitted to the "
                                          "complete-data likelihood ``log w_z + log N_z(a_A)`` instead of the "
                                          "mixture's marginal one.  Which component acts is then evidence, not a "
                                          "latent drawn afresh at every step, so only the kept hidden state can "
                                          "explain where the aimed actions point; the world still draws the "
                                          "component from the weights when it replays the logged policy "
                                          "(docs/deconfounding.md)")
    centre_draws: int = option(8, "with ``response_steps=\"deviation\"``: the new users (draws of ``pi_h`` at an "
                                  "episode's first step) whose mean response an aimed step's gradient is taken "
                                  "relative to (one more pass of the response's network per draw)", minimum=1)
    type_init_epochs: int = option(10, "with hidden types (``WorldConfig.hidden_types``): epochs fitting the "
                                       "networks to a k-means clustering of the training episodes (by their mean "
                                       "logged actions) before the exact likelihood, without which the types start "
                                       "alike and one ends with all the weight (:mod:`sb3_demer.training.types`); "
                                       "0: none", minimum=0)
    seed: int | None = option(None, "seed of the split, the minibatches, the noise and the networks")

    def __post_init__(self) -> None:
        if not (isinstance(self.val_fraction, numbers.Real) and 0.0 < self.val_fraction < 1.0):
            raise ValueError(f"val_fraction: expected a value in (0, 1), found {self.val_fraction!r}")
        if not (isinstance(self.lr_decay, numbers.Real) and 0.0 < self.lr_decay <= 1.0):
            raise ValueError(f"lr_decay: expected a value in (0, 1], found {self.lr_decay!r}")
        for name in ("patience", "batch_size", "n_samples", "centre_draws"):
            object.__setattr__(self, name, _integer(name, getattr(self, name), 1))
        object.__setattr__(self, "lr_patience", _integer("lr_patience", self.lr_patience, 0))
        object.__setattr__(self, "type_init_epochs", _integer("type_init_epochs", self.type_init_epochs, 0))
        if self.posterior not in (None, True, False):
            raise ValueError(f"posterior: expected True, False or None (on for a deconfounding world), found "
                             f"{self.posterior!r}")
        if not (isinstance(self.learning_rate, numbers.Real) and math.isfinite(self.learning_rate)
                and self.learning_rate > 0):
            raise ValueError(f"learning_rate: expected a finite value > 0, found {self.learning_rate!r}")
        self._check_response_steps()
        if not isinstance(self.aimed_component, bool):
            raise ValueError(f"aimed_component: expected True or False, found {self.aimed_component!r}")
        if self.aimed_component and self.response_steps == "all":
            raise ValueError(f"aimed_component: the components are named by the aimed steps' detector, which runs "
                             f"with response_steps='unaimed', 'pinned' or 'deviation', found "
                             f"response_steps={self.response_steps!r}")




@documented
@dataclass(frozen=True)
class MethodOptions(_Config):
    """The adversarial methods' constructor options that are no component's setting: which trainer fits the world,
    and the settings of the discriminator and of the likelihood trainer not taken from the other options."""

    trainer: str = option("adversarial", "``\"adversarial\"`` (the paper's Algorithm 1, "
                                         ":class:`~sb3_demer.training.AdversarialTrainer`) or, beyond the paper, "
                                         "``\"likelihood\"``: the same networks fitted by maximum marginal likelihood "
                                         "of the logs alone, with a held-out early stop and no simulation, critic or "
                                         "discriminator (:class:`~sb3_demer.training.LikelihoodTrainer`; ``learn``'s "
                                         "``total_timesteps`` then counts logged samples processed, at most; it takes "
                                         "``val_fraction``, ``likelihood_batch_size``, ``likelihood_samples``, ``seed`` "
                                         "and ``likelihood_kwargs``, the adversarial trainer's other options do not "
                                         "apply to it)", cli=GROUNDING, flag="--likelihood-only", const="likelihood",
                          choices=TRAINERS)
    disc_net_arch: tuple[int, ...] | None = option(None, "hidden layers of the discriminator (``None``: ``net_arch``, "
                                                         "as the paper)")
    disc_kwargs: dict[str, Any] | None = option(None, "settings of :class:`~sb3_demer.config.DiscriminatorConfig` "
                                                      "(``n_updates``, ``batch_size``, ``learning_rate``, "
                                                      "``max_logit``, ``reward_form``, ``gradient_penalty``, "
                                                      "``all_rollouts``, ``absorbing``)")
    likelihood_kwargs: dict[str, Any] | None = option(None, "settings of :class:`~sb3_demer.config.LikelihoodConfig` "
                                                            "for ``trainer=\"likelihood\"`` (``patience``, "
                                                            "``learning_rate``, ...), over those taken from the options "
                                                            "above")


@documented
@dataclass(frozen=True)
class RuntimeConfig(_Config):
    """Where a method writes and what it uses while it trains (not saved with the world)."""

    tensorboard_log: str | None = option(None, "folder of TensorBoard runs (``None``: no TensorBoard)")
    device: str = option("auto", "torch device (``\"auto\"``: cuda if available)")
    verbose: int = option(0, "0 silent, 1 SB3's stdout tables")
    n_threads: int | None = option(1, "torch threads while ``learn`` runs (default 1, safe when other work shares the "
                                      "cores; ``None`` leaves torch's setting; see docs/design.md)")


def iteration_steps(n_agents: int, n_generator_steps: int, n_envs: int, horizon: int) -> int:
    """Simulated steps of one adversarial iteration: ``K`` generator steps x learning agents x ``N`` x ``T``.

    9,600 with the paper's ``K = 3``, two agents, ``N = 200``, ``T = 8``.
    """
    return n_generator_steps * n_agents * n_envs * horizon


def resolve_algo(algo: Any) -> tuple[str, type]:
    """``"TRPO"``, ``"PPO"``, ``"A2C"`` or any SB3 ``OnPolicyAlgorithm`` subclass -> ``(name, class)``."""
    from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm

    if isinstance(algo, type):
        if not issubclass(algo, OnPolicyAlgorithm):
            raise TypeError(f"algo: expected an SB3 OnPolicyAlgorithm subclass, found {algo.__name__}")
        return algo.__name__, algo
    name = str(algo).upper()
    if name == "TRPO":  # sb3-contrib's, its actor gradients in one backward pass (sb3_demer/training/trpo.py)
        from sb3_demer.training.trpo import TRPO

        return name, TRPO
    if name in ("PPO", "A2C"):
        import stable_baselines3

        return name, getattr(stable_baselines3, name)
    raise ValueError(f"algo: expected 'TRPO', 'PPO', 'A2C' or an OnPolicyAlgorithm class, found {algo!r}")


def merge_kwargs(*parts: Mapping[str, Any]) -> dict[str, Any]:
    """Constructor arguments from several sources, later ones winning; ``disc_kwargs``, ``agent_kwargs`` and
    ``likelihood_kwargs`` are merged key by key."""
    out: dict[str, Any] = {}
    for part in parts:
        for key, value in part.items():
            if key in ("disc_kwargs", "agent_kwargs", "likelihood_kwargs") and isinstance(value, Mapping):
                out[key] = {**out.get(key, {}), **value}
            else:
                out[key] = value
    return out
