"""The procedures that produce a rebuilt world: the adversarial trainer (DEMER, MAIL, GAIL), maximum marginal
likelihood (any of them) and behaviour cloning (SUP)."""

from sb3_demer.training.adversarial import AdversarialTrainer
from sb3_demer.training.bc import BehaviourCloningTrainer
from sb3_demer.training.likelihood_trainer import LikelihoodTrainer

__all__ = ["AdversarialTrainer", "BehaviourCloningTrainer", "LikelihoodTrainer"]
