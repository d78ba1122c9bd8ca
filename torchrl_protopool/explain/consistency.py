"""Whether a prototype student's explanations hold still: under small observation noise,
from one step of an episode to the next, and from one training seed to another."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase

from torchrl_protopool import keys
from torchrl_protopool.data import TeacherDataset
from torchrl_protopool.explain.explanation import prototype_head
from torchrl_protopool.explain.quality import CHUNK, ExplanationInputError, decision_ranking
from torchrl_protopool.modules.policy import StudentPolicy

__all__ = ["explanation_stability", "prototype_consistency"]

#: a norm below this is treated as 0 in the relative changes
TINY = 1e-12


def _stored(dataset: TeacherDataset, key) -> bool:
    return key in dataset.all_rows.keys(include_nested=True)


def _perturbed_keys(student: StudentPolicy, dataset: TeacherDataset, on: str) -> tuple[list, str]:
    """The keys whose values get noise, and whether they are the observations or the latent."""
    observations = list(student.encoder.in_keys)
    stored = all(_stored(dataset, k) for k in observations)
    if on not in ("auto", "observation", "latent"):
        raise ExplanationInputError(f"on must be 'auto', 'observation' or 'latent', got {on!r}.")
    if on == "observation" and not stored:
        raise ExplanationInputError(
            f"the dataset stores no observation {observations}: pass on='latent' (noise on the teacher's latent) "
            "or a dataset collected with its observations."
        )
    if on == "latent" or not stored:
        return [dataset.latent_key], "latent"
    return observations, "observation"


def _std(dataset: TeacherDataset, inputs: list) -> dict:
    """Per input key, the dataset's standard deviation of each dimension (float64 sums)."""
    total: dict = {}
    n = 0
    for _, chunk in dataset.iter_chunks(CHUNK, keys=inputs):
        for key in inputs:
            x = chunk.get(key).double()
            s, s2 = total.get(key, (0.0, 0.0))
            total[key] = (s + x.sum(0), s2 + x.pow(2).sum(0))
        n += len(chunk)
    return {key: ((s2 / n - (s / n).pow(2)).clamp_min(0).sqrt()).float() for key, (s, s2) in total.items()}


def _noisy(x: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
    """``x + noise``, kept in ``x``'s dtype (integer inputs, e.g. pixels, rounded and clamped)."""
    if x.dtype.is_floating_point:
        return x + noise.to(x.dtype)
    info = torch.iinfo(x.dtype)
    return (x.double() + noise).round().clamp(info.min, info.max).to(x.dtype)


def _flat(td: TensorDictBase, inputs: list) -> torch.Tensor:
    return torch.cat([td.get(k).reshape(len(td), -1).double() for k in inputs], -1)


def _episode_of(chunk: TensorDictBase, has_source: bool) -> torch.Tensor:
    """[B, 2] (source, episode): episode ids are per source in an online dataset."""
    episode = chunk.get(keys.EPISODE).reshape(-1)
    source = chunk.get(keys.SOURCE).reshape(-1) if has_source else torch.zeros_like(episode)
    return torch.stack([source, episode], -1)


@torch.no_grad()
def explanation_stability(
    student: StudentPolicy,
    dataset: TeacherDataset,
    noise_scales: Sequence[float] = (0.01, 0.05, 0.1),
    seed: int = 0,
    on: str = "auto",
) -> dict:
    """Stability: does the explanation of a decision survive small changes of the state?

    Each dataset state is explained (:func:`~torchrl_protopool.explain_decisions`: the top prototype and the
    ranking of the top 3 behind the decision), then explained again with Gaussian noise
    added to its observation, of standard deviation ``scale`` × that observation
    dimension's standard deviation over the dataset; the noisy observation goes through the
    student's encoder (the teacher's, frozen). Where the dataset stores no observation (or
    with ``on="latent"``) the noise goes on the stored latent instead, relative to each
    latent dimension's std; ``perturbed`` says which.

    How to read it: ``top_unchanged[i]`` is the fraction of states whose top prototype is
    the same under ``noise_scales[i]``, ``top3_unchanged[i]`` the fraction whose top-3
    ranking is identical (same prototypes, same order), ``decision_unchanged[i]`` whose
    action is. ``ris_median[i]`` (after the relative input stability of Agarwal et al.) is the
    median over states of ‖Δsimilarity‖ / ‖similarity‖ divided by ‖Δinput‖ / ‖input‖: 0
    when the similarities do not move, 1 when they move in proportion to the input, large
    when a small change of the state reshuffles the explanation. ``consecutive`` compares
    each state with the next step of its episode (no noise): how often the explanation
    carries over from one step to the next.

    Args:
        student: a prototype student.
        dataset: the teacher dataset; its rows carry episode ids and steps.
        noise_scales: noise standard deviations, as fractions of each dimension's std.
        seed: seeds the noise (a ``torch.Generator``: the global stream is untouched).
        on: ``"auto"`` (observations where stored, else latents), ``"observation"`` or ``"latent"``.

    Returns:
        ``{"perturbed", "states", "seed", "noise_scales", "top_unchanged", "top3_unchanged",
        "decision_unchanged", "ris_median", "consecutive": {"pairs", "top_unchanged",
        "top3_unchanged"}}`` (lists over ``noise_scales``).

    Examples:
        >>> from torchrl_protopool.explain import explanation_stability
        >>> s = explanation_stability(student, dataset, noise_scales=(0.01, 0.1))
        >>> s["perturbed"], len(s["top_unchanged"])
        ('observation', 2)
        >>> s["top_unchanged"], s["consecutive"]["top_unchanged"]  # depend on the student  # doctest: +SKIP
        ([0.99, 0.93], 0.95)
    """
    head = prototype_head(student)
    top = min(3, head.num_prototypes)
    inputs, perturbed = _perturbed_keys(student, dataset, on)
    std = _std(dataset, inputs)
    generator = torch.Generator().manual_seed(seed)
    has_source = _stored(dataset, keys.SOURCE)
    read = [*inputs, keys.EPISODE, keys.STEP] + ([keys.SOURCE] if has_source else [])
    scales = [float(s) for s in noise_scales]
    same_top, same_top3, same_decision = [0] * len(scales), [0] * len(scales), [0] * len(scales)
    ris: list[list[torch.Tensor]] = [[] for _ in scales]
    tops, episodes, steps = [], [], []
    count = 0
    for _, chunk in dataset.iter_chunks(CHUNK, keys=read):
        clean = chunk.select(*inputs)
        base = decision_ranking(student, clean, top)
        tops.append(base["decision_prototypes"])
        episodes.append(_episode_of(chunk, has_source))
        steps.append(chunk.get(keys.STEP).reshape(-1))
        sim, x = base["similarity"].double(), _flat(clean, inputs)
        for i, scale in enumerate(scales):
            noisy = clean.clone()
            for key in inputs:
                value = clean.get(key)
                noise = torch.randn(value.shape, generator=generator, dtype=torch.float64) * std[key].double() * scale
                noisy.set(key, _noisy(value, noise))
            moved = decision_ranking(student, noisy, top)
            same_top[i] += int((moved["decision_prototypes"][:, 0] == base["decision_prototypes"][:, 0]).sum())
            same_top3[i] += int((moved["decision_prototypes"] == base["decision_prototypes"]).all(-1).sum())
            same_decision[i] += int((moved["decision"] == base["decision"]).sum())
            rel_sim = (moved["similarity"].double() - sim).norm(dim=-1) / sim.norm(dim=-1).clamp_min(TINY)
            rel_in = (_flat(noisy, inputs) - x).norm(dim=-1) / x.norm(dim=-1).clamp_min(TINY)
            ris[i].append(rel_sim / rel_in.clamp_min(TINY))
        count += len(chunk)
    if count == 0:
        raise ExplanationInputError("the dataset is empty: collect some states first.")
    ranked, episode, step = torch.cat(tops), torch.cat(episodes), torch.cat(steps)
    # consecutive rows of one episode, one step apart (the dataset stores episodes in order)
    pair = (episode[1:] == episode[:-1]).all(-1) & (step[1:] == step[:-1] + 1)
    pairs = int(pair.sum())
    following = {
        "pairs": pairs,
        "top_unchanged": float((ranked[1:, 0] == ranked[:-1, 0])[pair].float().mean()) if pairs else None,
        "top3_unchanged": float((ranked[1:] == ranked[:-1]).all(-1)[pair].float().mean()) if pairs else None,
    }
    return {
        "perturbed": perturbed,
        "states": count,
        "seed": seed,
        "noise_scales": scales,
        "top_unchanged": [c / count for c in same_top],
        "top3_unchanged": [c / count for c in same_top3],
        "decision_unchanged": [c / count for c in same_decision],
        "ris_median": [float(torch.cat(r).median()) for r in ris],
        "consecutive": following,
    }


def _nearest_states(prototypes: torch.Tensor, dataset: TeacherDataset) -> tuple[torch.Tensor, torch.Tensor]:
    """Per prototype [M, D], the index of the dataset state nearest it in the teacher's
    latent space (the first on a tie) and that state's latent [M, D]."""
    prototypes = prototypes.detach().float().cpu()
    best = torch.full((len(prototypes),), float("inf"))
    index = torch.zeros(len(prototypes), dtype=torch.long)
    for start, chunk in dataset.iter_chunks(CHUNK, keys=[dataset.latent_key]):
        dist = torch.cdist(prototypes, chunk.get(dataset.latent_key).float())  # [M, B]
        value, where = dist.min(1)
        better = value < best
        best, index = torch.where(better, value, best), torch.where(better, where + start, index)
    return index, dataset.latents(index)


def _match(cost: torch.Tensor) -> tuple[list[int], list[int], str]:
    """Pairs of rows and columns of least total ``cost``: Hungarian (scipy), else greedy."""
    try:
        from scipy.optimize import linear_sum_assignment
    except ImportError:  # greedy: the cheapest remaining pair first
        rows: list[int] = []
        cols: list[int] = []
        flat = cost.flatten().argsort(stable=True).tolist()
        for f in flat:
            r, c = divmod(f, cost.shape[1])
            if r not in rows and c not in cols:
                rows.append(r)
                cols.append(c)
        return rows, cols, "greedy"
    r, c = linear_sum_assignment(cost.double().numpy())
    return r.tolist(), c.tolist(), "hungarian"


@torch.no_grad()
def prototype_consistency(
    student_a: StudentPolicy, student_b: StudentPolicy, dataset: TeacherDataset, neighbourhood: int = 5
) -> dict:
    """Seed consistency: do two runs (e.g. two training seeds) find the same prototypes?

    Each prototype of each student is mapped to its nearest dataset state in the teacher's
    latent space (raw latents: the two φ differ); the prototypes of ``student_a`` and
    ``student_b`` are then matched one to one by the latent distances between those states
    (Hungarian matching, ``scipy.optimize.linear_sum_assignment``; a greedy matching without
    scipy), and a matched pair counts as the same prototype when its two states lie in the
    same episode within ``neighbourhood`` steps of each other.

    How to read it: ``consistency`` is the fraction of matched pairs that are the same
    prototype: 1.0 for a student with itself, near 0 for runs that explain with different
    parts of the data. ``pairs`` lists the matched ``[a, b]`` prototypes, with their states'
    ``distance`` and ``same_neighbourhood``.

    Args:
        student_a, student_b: prototype students of the same teacher (their numbers of
            prototypes may differ: min(M_a, M_b) pairs are matched).
        dataset: the teacher dataset; its rows carry episode ids and steps.
        neighbourhood: w, the largest step difference within an episode that still counts.

    Returns:
        ``{"consistency", "pairs", "distance", "same_neighbourhood", "nearest_a", "nearest_b",
        "neighbourhood", "matching" ("hungarian" or "greedy")}``.

    Examples:
        >>> from torchrl_protopool.explain import prototype_consistency
        >>> prototype_consistency(student, student, dataset)["consistency"]  # a run agrees with itself
        1.0
    """
    heads = prototype_head(student_a), prototype_head(student_b)
    if heads[0].latent_dim != heads[1].latent_dim or heads[0].latent_dim != dataset.meta["latent_dim"]:
        raise ExplanationInputError(
            f"latent sizes differ (students {heads[0].latent_dim} and {heads[1].latent_dim}, dataset "
            f"{dataset.meta['latent_dim']}): compare students distilled from the same teacher, on its dataset."
        )
    if neighbourhood < 0:
        raise ExplanationInputError(f"neighbourhood must be a number of steps ≥ 0, got {neighbourhood}.")
    (near_a, z_a), (near_b, z_b) = (_nearest_states(h.prototypes, dataset) for h in heads)
    cost = torch.cdist(z_a, z_b)
    rows, cols, method = _match(cost)
    read = [keys.EPISODE, keys.STEP] + ([keys.SOURCE] if _stored(dataset, keys.SOURCE) else [])
    states = dataset.rows(torch.cat([near_a, near_b]), read)
    episode = _episode_of(states, _stored(dataset, keys.SOURCE))
    step = states.get(keys.STEP).reshape(-1)
    m_a = len(near_a)
    same = [
        bool((episode[r] == episode[m_a + c]).all() and abs(int(step[r]) - int(step[m_a + c])) <= neighbourhood)
        for r, c in zip(rows, cols, strict=True)
    ]
    return {
        "consistency": sum(same) / len(same),
        "pairs": [[r, c] for r, c in zip(rows, cols, strict=True)],
        "distance": [float(cost[r, c]) for r, c in zip(rows, cols, strict=True)],
        "same_neighbourhood": same,
        "nearest_a": near_a.tolist(),
        "nearest_b": near_b.tolist(),
        "neighbourhood": neighbourhood,
        "matching": method,
    }
