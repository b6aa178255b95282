"""The procedures that produce a rebuilt world: the adversarial trainer (DEMER, MAIL, GAIL) and behaviour cloning (SUP)."""

from sb3_demer.training.adversarial import AdversarialTrainer
from sb3_demer.training.bc import BehaviourCloningTrainer

__all__ = ["AdversarialTrainer", "BehaviourCloningTrainer"]
