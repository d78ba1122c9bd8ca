"""Per-decision explanations of a prototype student."""

from __future__ import annotations

import copy
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import ExplorationType, set_exploration_type

from torchrl_protopool import keys
from torchrl_protopool.data import TeacherDataset
from torchrl_protopool.modules.policy import StudentPolicy, module_device
from torchrl_protopool.modules.prototype_head import PrototypeHead

__all__ = ["explain_decisions", "explanation_to_dict", "prototype_head"]


def prototype_head(student: StudentPolicy) -> PrototypeHead:
    """The student's :class:`PrototypeHead`, or a clear error for a head without prototypes."""
    head = student.head
    if not isinstance(head, PrototypeHead):
        raise TypeError(
            f"{type(student).__name__} has no prototypes to explain with (head {type(head).__name__}): "
            "explain a SharedPWNet, PWNet or PWNetStar."
        )
    return head


def _prototype_table(head: PrototypeHead, dataset: TeacherDataset | None) -> TensorDict:
    """[M] per prototype: the actions it serves, the dataset state it was pushed onto."""
    slots = head.assigned_prototypes()  # [N, K], -1 for an empty slot
    serves = torch.stack([(slots == m).any(-1) for m in range(head.num_prototypes)])  # [M, N]
    index = head.prototype_index.clone()
    table = TensorDict({"dataset_index": index, "actions": serves}, [head.num_prototypes])
    if dataset is not None and bool((index >= 0).all()):
        rows = dataset.rows(index)
        table["episode"], table["step"] = rows.get(keys.EPISODE).reshape(-1), rows.get(keys.STEP).reshape(-1)
        if keys.FRAME in rows.keys():
            table["frame"] = rows.get(keys.FRAME)
        obs = rows.get("observation", None)
        if obs is not None and obs.ndim == 4:  # pixel observations: the stacked frames the net sees
            table["stack"] = obs
    return table


def _head_outputs(
    student: StudentPolicy, head: PrototypeHead, td: TensorDictBase
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The student's greedy action on a [B] batch, and its head's output, similarities and
    slot similarities, in eval mode (no Gumbel noise), computed where the student is and
    returned on the CPU; the training mode is restored after."""
    td = td.copy().to(student.device)
    was_training = student.training
    student.eval()
    if student.latent_key not in td.keys(include_nested=True):
        td = student.encoder(td)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = student.act_from_latent(td)
    student.train(was_training)
    output, sim, _, slot_sim, _ = head.eval()(td.get(student.latent_key))
    head.train(was_training)
    return td.get(keys.ACTION).cpu(), output.cpu(), sim.cpu(), slot_sim.cpu()


def _on_cpu(head: PrototypeHead) -> PrototypeHead:
    """The head itself on the CPU, else a CPU copy: the tables index CPU datasets."""
    return head if module_device(head).type == "cpu" else copy.deepcopy(head).cpu()


def _attributions(
    head: PrototypeHead, output: torch.Tensor, slot_sim: torch.Tensor, discrete: bool, top: int
) -> dict[str, torch.Tensor]:
    """Each slot's and each prototype's part of every output, the ``top`` prototypes per output
    by |part|, the decision, and the prototypes ranked behind it."""
    contribution = slot_sim.flatten(1).unsqueeze(1) * head.weight.unsqueeze(0)  # [B, N, N·K]
    holder = head.assigned_prototypes().reshape(-1)  # prototype held by each of the N·K slots
    per_proto = torch.zeros(output.shape[0], head.num_actions, head.num_prototypes)
    filled = holder >= 0  # an empty slot (-1) belongs to no prototype
    per_proto.index_add_(2, holder[filled], contribution[..., filled])
    order = per_proto.abs().topk(min(top, head.num_prototypes), dim=-1).indices
    decision = output.argmax(-1) if discrete else output.abs().argmax(-1)
    return {
        "contribution": contribution,
        "prototype_contribution": per_proto,
        "top_prototypes": order,
        "top_contributions": per_proto.gather(-1, order),
        "decision": decision,
        "decision_prototypes": order[torch.arange(output.shape[0]), decision],
    }


@torch.no_grad()
def explain_decisions(
    student: StudentPolicy, tensordict: TensorDictBase, dataset: TeacherDataset | None = None, top: int = 3
) -> TensorDict:
    """Explain the student's decisions on one state or a batch (e.g. a rollout).

    For each state and each action (output dimension): its slots, the prototype each holds,
    the state's similarity to every prototype, each slot's contribution to the output
    (W · slot similarity), the prototypes' summed contributions and the ``top`` ones. For
    each prototype: the actions it serves and the real training state it was pushed onto
    (dataset index, episode, step, stored frame and, for pixel observations, the stacked
    frames of that state, with ``dataset``).

    Args:
        student: a prototype student (SharedPWNet, PWNet, PWNetStar).
        tensordict: states with the observation or the latent, batch size ``[]`` or ``[B]``.
        dataset: the teacher dataset the student was trained on.
        top: how many prototypes to rank per decision.

    Returns:
        A TensorDict with batch size ``[]`` holding ``states`` [B] (``action``, ``output``,
        ``similarity`` [B, M], ``slot_similarity`` [B, N, K], ``contribution`` [B, N, N·K]
        (slot j's part of output n), ``prototype_contribution`` [B, N, M],
        ``top_prototypes`` / ``top_contributions`` [B, N, top] ranked by |contribution|,
        ``decision`` [B] (the chosen action, discrete; the output with the largest |value|,
        continuous), ``decision_prototypes`` [B, top]), ``slots`` [N, K] (``prototype``,
        the index each slot holds) and ``prototypes`` [M] (see above).

    Examples:
        >>> from torchrl_protopool import SharedPWNet, make_env, wrap_teacher
        >>> from torchrl_protopool.teachers import load_demo_teacher
        >>> env = make_env("LunarLander-v3")
        >>> teacher = wrap_teacher(load_demo_teacher(env), env=env)
        >>> student = SharedPWNet(teacher, num_prototypes=6, num_slots=2)  # untrained: shapes only
        >>> expl = explain_decisions(student, env.rollout(10, student))
        >>> expl["states", "decision_prototypes"].shape  # the 3 prototypes behind each of 10 decisions
        torch.Size([10, 3])
        >>> from torchrl_protopool.training import push_prototypes
        >>> _ = push_prototypes(student.head, dataset)  # as training does: prototypes become real states
        >>> expl = explain_decisions(student, env.rollout(10, student), dataset)
        >>> expl["prototypes", "episode"].shape, expl["prototypes", "step"].shape  # where each one comes from
        (torch.Size([6]), torch.Size([6]))
    """
    head = prototype_head(student)
    single = tensordict.batch_dims == 0
    td = tensordict.unsqueeze(0) if single else tensordict.reshape(-1)
    action, output, sim, slot_sim = _head_outputs(student, head, td)
    head = _on_cpu(head)
    ranked = _attributions(head, output, slot_sim, student.discrete, top)
    states = TensorDict(
        {"action": action, "output": output, "similarity": sim, "slot_similarity": slot_sim, **ranked},
        [output.shape[0]],
    )
    slots = TensorDict({"prototype": head.assigned_prototypes()}, [head.num_actions, head.num_slots])
    out = TensorDict({"states": states, "slots": slots, "prototypes": _prototype_table(head, dataset)}, [])
    if single:
        out["states"] = states[0]
    return out


def explanation_to_dict(explanation: TensorDictBase) -> dict[str, Any]:
    """A JSON-able nested dict of lists (frames left out: they belong in images)."""

    def convert(td: TensorDictBase) -> dict[str, Any]:
        res: dict[str, Any] = {}
        for key, value in td.items():
            if isinstance(value, TensorDictBase):
                res[key] = convert(value)
            elif key != "frame":
                res[key] = value.tolist()
        return res

    return convert(explanation)
