"""Every tensordict key the library reads or writes, in one place.

Each key is a default: the classes that use one take it as an argument or through
``set_keys`` (as TorchRL's losses do), so a user who renames one renames it on both sides,
e.g. ``wrap_teacher(actor, teacher_action_key=k)`` writes the labels that
``PrototypeDistillationLoss(...).set_keys(teacher_action=k)`` reads.

Examples:
    >>> from torchrl_protopool import keys
    >>> keys.TEACHER_ACTION, keys.SIMILARITY
    (('teacher', 'action'), ('protopool', 'similarity'))
"""

from __future__ import annotations

__all__ = [
    "ACTION",
    "ASSIGNMENT",
    "EPISODE",
    "EPISODE_REWARD",
    "FRAME",
    "GREEDY_ACTION",
    "LATENT",
    "LOGITS",
    "OBSERVATION",
    "OUTPUT",
    "PROTOPOOL",
    "SIMILARITY",
    "SLOT_SIMILARITY",
    "SOURCE",
    "SQ_DISTANCE",
    "STEP",
    "STEP_COUNT",
    "STUDENT_ACTION",
    "TEACHER_ACTION",
    "TEACHER_LOGITS",
]

#: the action an env executes, and the observation it returns (TorchRL's own conventions)
ACTION = "action"
OBSERVATION = "observation"
#: the frozen teacher encoder's output, the input of every student head
LATENT = "latent"
#: a discrete student's logits
LOGITS = "logits"
#: the teacher's deterministic answer on a state: the distillation label
TEACHER_ACTION = ("teacher", "action")
#: a discrete teacher's logits or Q-values (for ``distill="kl"``)
TEACHER_LOGITS = ("teacher", "logits")

#: the group under which prototype students write their interpretable intermediates
PROTOPOOL = "protopool"
#: [.., M] state–prototype similarities ``log((d² + 1) / (d² + 1e-5))``
SIMILARITY = (PROTOPOOL, "similarity")
#: [.., M] squared distances in φ space between the state and each prototype
SQ_DISTANCE = (PROTOPOOL, "sq_distance")
#: [.., N, K] each slot's similarity (the prototypes it holds, weighted by the assignment)
SLOT_SIMILARITY = (PROTOPOOL, "slot_similarity")
#: [.., N, M, K] weight of each prototype in each slot
ASSIGNMENT = (PROTOPOOL, "assignment")
#: a continuous student's unclamped output, before it is clamped to the action spec
OUTPUT = (PROTOPOOL, "output")

#: the policy's own action where an evaluation protocol replaced some by random ones
GREEDY_ACTION = "greedy_action"
#: the student's choice where online distillation executed the teacher's instead
STUDENT_ACTION = "student_action"

#: dataset rows: the episode a state belongs to, its step in it, a small rendered frame,
#: and who drove (0: the teacher's own episodes, r + 1: online round r)
EPISODE = "episode"
STEP = "step"
FRAME = "frame"
SOURCE = "source"

#: what the env's counters write (TorchRL's ``StepCounter`` and ``RewardSum`` defaults):
#: the step within the episode, and the return so far
STEP_COUNT = "step_count"
EPISODE_REWARD = "episode_reward"
