"""Automatic pool sizing: a harder teacher gets a larger pool, an interrupted search resumes
where it stopped, the curve is recorded, and ``protopool distill --size auto`` runs end to end."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import OneHot
from torchrl.modules import QValueActor

from torchrl_protopool import (
    CheckpointError,
    DistillConfig,
    Distiller,
    PoolSizeSearch,
    PushSchedule,
    SharedPWNet,
    SizeSearchConfig,
    StudentPolicy,
    TeacherDataset,
    load_named_teacher,
    wrap_teacher,
)
from torchrl_protopool.cli import main
from torchrl_protopool.data.teacher_dataset import new_buffer
from torchrl_protopool.explain import plot_size_search
from torchrl_protopool.training import FidelityGate, LowFidelityWarning
from torchrl_protopool.training.sizing import SEARCH_FILE
from torchrl_protopool.workflows import distill_run

#: the full run's schedule, and the search's: candidates train it compressed to 12 epochs
CONFIG = DistillConfig(epochs=24, freeze_last=6, batch_size=64, val_fraction=0.25, push=PushSchedule(start=6))
SIZING = SizeSearchConfig(epochs=12, patience=4, max_prototypes=24)
RECORD_FIELDS = {"prototypes", "slots", "val_accuracy", "reference", "within_tolerance", "seconds", "epochs", "stopped"}


class NearestCentre(nn.Module):
    """Q-values of a synthetic teacher: per action, minus the squared distance to the nearest
    of the centres it owns."""

    def __init__(self, centres: torch.Tensor, owner: torch.Tensor, num_actions: int) -> None:
        super().__init__()
        self.register_buffer("centres", centres)
        self.register_buffer("owner", owner)
        self.num_actions = num_actions

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        closeness = -torch.cdist(x, self.centres).pow(2)
        q = torch.full((*x.shape[:-1], self.num_actions), -float("inf"))
        return q.scatter_reduce(-1, self.owner.expand_as(closeness), closeness, "amax")


def _synthetic(name: str, centres: torch.Tensor, owner: torch.Tensor, spread: float):
    """A 3-action teacher on 4-d latents (its observations) and 12 episodes of 100 states drawn
    around its centres, labelled by it."""
    actor = QValueActor(NearestCentre(centres, owner, 3), in_keys=["observation"], spec=OneHot(3))
    teacher = wrap_teacher(actor, encoder="identity", latent_dim=4)
    gen = torch.Generator().manual_seed(0)
    rows = 1200
    obs = centres[torch.randint(len(centres), (rows,), generator=gen)] + spread * torch.randn(rows, 4, generator=gen)
    td = TensorDict(
        {"observation": obs, "episode": torch.arange(rows) // 100, "step": torch.arange(rows) % 100}, [rows]
    )
    teacher.label(td)
    buffer = new_buffer(rows)
    buffer.extend(td)
    meta = {"size": rows, "episodes": 12, "latent_key": "latent", "latent_dim": 4, "discrete": True, "num_actions": 3}
    meta |= {"has_logits": True, "label_key": ["teacher", "action"], "logits_key": ["teacher", "logits"], "name": name}
    return teacher, TeacherDataset(buffer, meta)


@pytest.fixture(scope="module")
def easy():
    """The actions follow one direction: three centres on a line, one per action."""
    centres = torch.zeros(3, 4)
    centres[:, 0] = torch.tensor([0.0, 3.0, 6.0])
    return _synthetic("easy", centres, torch.arange(3), spread=1.0)


@pytest.fixture(scope="module")
def hard():
    """The actions tile the latent space: 18 random centres, 6 per action."""
    centres = 3 * torch.randn(18, 4, generator=torch.Generator().manual_seed(1))
    return _synthetic("hard", centres, torch.arange(18) % 3, spread=0.7)


def _search(pair, out_dir, sizing=SIZING) -> PoolSizeSearch:
    teacher, dataset = pair
    return PoolSizeSearch(teacher, dataset, CONFIG, sizing, out_dir=out_dir, logger=None, progress=False)


def test_a_harder_teacher_gets_a_larger_pool(easy, hard, tmp_path):
    rng = torch.random.get_rng_state()
    easy_search, hard_search = _search(easy, tmp_path / "easy"), _search(hard, tmp_path / "hard")
    easy_size, hard_size = easy_search.search(), hard_search.search()
    assert torch.equal(torch.random.get_rng_state(), rng)  # the caller's random stream is left alone
    queue = SIZING.candidates(3)  # smallest first: a later pool is a larger one (more prototypes, or slots)
    assert queue.index(hard_size) > queue.index(easy_size), (easy_search.candidates, hard_search.candidates)
    for search, size in ((easy_search, easy_size), (hard_search, hard_size)):
        *smaller, chosen = search.candidates
        assert (chosen["prototypes"], chosen["slots"]) == size and chosen["within_tolerance"]
        assert not any(c["within_tolerance"] for c in smaller)  # the first within tolerance, smallest first
        assert chosen["val_accuracy"] >= search.reference["bound"] > max([c["val_accuracy"] for c in smaller] or [0])


def test_the_curve_is_recorded(hard, tmp_path):
    search = _search(hard, tmp_path)
    assert search.search() == search.chosen
    record = json.loads((tmp_path / SEARCH_FILE).read_text())
    assert record == json.loads(json.dumps(search.record))
    assert record["chosen"] == dict(zip(("prototypes", "slots"), search.chosen, strict=True))
    reference = record["reference"]
    assert reference["metric"] == "accuracy" and reference["value"] == pytest.approx(1 - reference["error"])
    # the reference is the fidelity gate's: what a Distiller on the same split measures
    probe = Distiller(SharedPWNet(hard[0], 3, 2), hard[1], CONFIG, logger=None, progress=False)
    assert reference["error"] == probe.reference_error()
    queue = SIZING.candidates(3)
    assert [(c["prototypes"], c["slots"]) for c in record["candidates"]] == queue[: len(record["candidates"])]
    for c in record["candidates"]:
        assert set(c) == RECORD_FIELDS and c["reference"] == reference["value"] and c["seconds"] > 0
        assert 1 <= c["epochs"] <= SIZING.epochs and c["stopped"] in (
            "within tolerance",
            "schedule done",
            "no improvement",
        )
        assert (tmp_path / "size_search" / f"P{c['prototypes']}-S{c['slots']}" / "checkpoint.pt").is_file()
    assert not list(tmp_path.glob("*.tmp"))
    drawn = plot_size_search(record, tmp_path / "size_search")
    assert drawn == [
        (f"P{c['prototypes']}-S{c['slots']}", c["val_accuracy"], c["seconds"]) for c in record["candidates"]
    ]
    assert (tmp_path / "size_search.png").read_bytes()[:4] == b"\x89PNG"


def _sized_run(pair, out_dir, config=CONFIG, sizing=SIZING):
    """The workflow with a size search: the search, then the chosen size's full run."""
    run = distill_run(out_dir, *pair, config, size=sizing, logger=None, progress=False)
    return run.search, run.distiller


def test_a_sized_run_trains_the_chosen_size_with_the_full_schedule(easy, tmp_path):
    search, final = _sized_run(easy, tmp_path)
    assert (final.student.head.num_prototypes, final.student.head.num_slots) == search.chosen
    assert len(final.history) == CONFIG.epochs and (tmp_path / "student.pt").is_file()
    assert final.fidelity[0]["reference"] == search.reference["value"]  # the gate's reference, measured alike
    assert _sized_run(easy, tmp_path)[1].history == final.history  # a rerun resumes: nothing left to train
    kept = search.kept  # the more faithful of the candidate and its retrain, recorded
    assert kept == json.loads((tmp_path / SEARCH_FILE).read_text())["kept"]
    judged = final.validation_fidelity(StudentPolicy.load(tmp_path / "student.pt", easy[0]))["val_fidelity"]
    assert judged == pytest.approx(max(kept["candidate_val_fidelity"], kept["final_val_fidelity"]))


def test_a_candidate_more_faithful_than_its_retrain_is_kept(hard, tmp_path, monkeypatch):
    """A full retrain that comes out less faithful than the candidate that chose its size
    (here: a learning rate too small to learn) gives way to the candidate's head, in
    ``student.pt`` and in the gate's report; a resumed fit ends the same way."""
    candidate = PoolSizeSearch.candidate_config(_search(hard, tmp_path))
    monkeypatch.setattr(PoolSizeSearch, "candidate_config", lambda self: candidate)
    weak = dataclasses.replace(CONFIG, lr=1e-6)
    sizing = SizeSearchConfig(prototypes=(6,), slots=(2,), epochs=12)

    first, final = _sized_run(hard, tmp_path, weak, sizing)
    assert first.kept["from"] == "candidate" and first.kept["candidate_val_fidelity"] > first.kept["final_val_fidelity"]
    saved = StudentPolicy.load(tmp_path / "student.pt", hard[0])
    assert final.validation_fidelity(saved)["val_fidelity"] == pytest.approx(first.kept["candidate_val_fidelity"])
    assert final.fidelity[0]["student"] == pytest.approx(first.kept["candidate_val_fidelity"])
    again, _ = _sized_run(hard, tmp_path, weak, sizing)  # a new process: the candidate's head from its checkpoint
    assert again.kept == first.kept
    resaved = StudentPolicy.load(tmp_path / "student.pt", hard[0]).head.state_dict()
    assert all(torch.equal(v, resaved[k]) for k, v in saved.head.state_dict().items())


def test_without_a_candidate_within_tolerance_the_most_faithful_is_chosen(hard, tmp_path):
    search = _search(hard, tmp_path, SizeSearchConfig(prototypes=(2, 3), slots=(2,), epochs=6, patience=2))
    with pytest.warns(LowFidelityWarning, match="no pool up to P3-S2"):
        chosen = search.search()
    assert not any(c["within_tolerance"] for c in search.candidates)
    best = max(search.candidates, key=lambda c: c["val_accuracy"])
    assert chosen == (best["prototypes"], best["slots"]) and search.record["chosen"]["prototypes"] == chosen[0]
    resumed = _search(hard, tmp_path, SizeSearchConfig(prototypes=(2, 3), slots=(2,), epochs=6, patience=2))
    with pytest.warns(LowFidelityWarning, match="no pool up to P3-S2"):  # taken up, it says so again
        assert resumed.search() == chosen
    (tmp_path / SEARCH_FILE).write_text("{")
    with pytest.raises(CheckpointError, match="not valid JSON"):
        search.search()


def test_candidates_are_judged_on_epochs_the_run_may_keep(hard, tmp_path):
    """Before the last push the held-out fidelity swings with every push: a candidate short of
    the tolerance trains on into the epochs whose model the run may keep, however impatient
    the search, and is judged there."""
    sizing = SizeSearchConfig(prototypes=(2,), slots=(2,), epochs=12, patience=1)
    search = _search(hard, tmp_path, sizing)
    with pytest.warns(LowFidelityWarning):
        search.search()
    (record,) = search.candidates
    probe = Distiller(SharedPWNet(hard[0], 2, 2), hard[1], search.candidate_config(), logger=None, progress=False)
    assert probe.first_keepable >= 6  # the window opens late in this schedule
    assert record["epochs"] > probe.first_keepable and record["stopped"] in ("no improvement", "schedule done")


def _spy_epochs(monkeypatch) -> list[tuple[str, int]]:
    """Record ``(candidate folder, epoch)`` of every epoch the distillers train."""
    trained: list[tuple[str, int]] = []
    run_epoch = Distiller.run_epoch

    def spy(self):
        trained.append((self.out_dir.name, self.epoch))
        return run_epoch(self)

    monkeypatch.setattr(Distiller, "run_epoch", spy)
    return trained


def test_an_interrupted_search_resumes_where_it_stopped(hard, tmp_path, monkeypatch):
    """Stopped after one candidate, then killed inside the next one: the rerun trains no
    finished candidate again, takes the killed one up from its checkpoint, and ends with the
    curve and the size of an uninterrupted search."""
    whole = _search(hard, tmp_path / "whole")
    whole.search()
    assert len(whole.candidates) >= 3  # the hard teacher's first candidates fall short
    part = _search(hard, tmp_path / "part")
    assert part.search(until_candidate=1) is None
    finished = part.candidates[0]
    assert json.loads((tmp_path / "part" / SEARCH_FILE).read_text())["chosen"] is None
    trained = _spy_epochs(monkeypatch)
    spied = Distiller.run_epoch

    def killed(self):
        if self.epoch == 3:
            raise KeyboardInterrupt  # killed during the second candidate's fourth epoch
        return spied(self)

    monkeypatch.setattr(Distiller, "run_epoch", killed)
    with pytest.raises(KeyboardInterrupt):
        _search(hard, tmp_path / "part").search()
    second = f"P{whole.candidates[1]['prototypes']}-S{whole.candidates[1]['slots']}"
    assert trained == [(second, e) for e in range(3)]
    trained.clear()
    monkeypatch.setattr(Distiller, "run_epoch", spied)
    resumed = _search(hard, tmp_path / "part")
    assert resumed.search() == whole.chosen
    first = f"P{whole.candidates[0]['prototypes']}-S{whole.candidates[0]['slots']}"
    assert first not in {name for name, _ in trained}  # finished: not trained again
    assert resumed.candidates[0] == finished  # its record is the one written then (its time too)
    assert min(e for name, e in trained if name == second) == 3  # taken up after its last checkpoint

    def timeless(candidates):
        return [{k: v for k, v in c.items() if k != "seconds"} for c in candidates]

    assert timeless(resumed.candidates) == timeless(whole.candidates)
    assert resumed.reference == whole.reference
    with pytest.raises(CheckpointError, match="search"):
        _search(hard, tmp_path / "part", dataclasses.replace(SIZING, patience=2)).search()


def test_compressed_candidate_schedule(hard):
    full = DistillConfig()  # 100 epochs: 20 frozen, pushes every 2 from 10, Gumbel warm-up 30
    short = PoolSizeSearch(*hard, full, SizeSearchConfig(epochs=30)).candidate_config()
    assert (short.epochs, short.freeze_last, short.push.start, short.push.every) == (30, 6, 3, 1)
    assert short.gumbel.warmup == 9 and short.lr_gamma**30 == pytest.approx(full.lr_gamma**100)
    assert not short.gate.enabled and CONFIG.gate.enabled
    same = _search(hard, None, SizeSearchConfig(epochs=24)).candidate_config()
    assert same == dataclasses.replace(CONFIG, gate=dataclasses.replace(CONFIG.gate, enabled=False))


def test_distill_size_auto_end_to_end(dataset, tmp_path, capsys):
    out = tmp_path / "auto"
    args = ["distill", "--data", str(dataset.path), "--out", str(out), "--size", "auto", "--max-prototypes", "8"]
    args += ["--epochs", "4", "--freeze-last", "1", "--push-start", "1", "--search-epochs", "2", "--eval-episodes", "0"]
    assert main(args) == 0
    record = json.loads((out / SEARCH_FILE).read_text())
    chosen = record["chosen"]
    assert f"pool size: P{chosen['prototypes']}-S{chosen['slots']}" in capsys.readouterr().out
    run = json.loads((out / "run.json").read_text())
    assert run["size"] == {**chosen, "search": SEARCH_FILE, "plot": "size_search.png"}
    metrics = json.loads((out / "metrics.json").read_text())["size_search"]
    assert metrics["candidates"] == record["candidates"] and metrics["prototypes"] == chosen["prototypes"]
    assert metrics["kept"] == record["kept"] and record["kept"]["from"] in ("candidate", "final run")
    student = StudentPolicy.load(out / "student.pt", load_named_teacher("demo")[0])
    assert (student.head.num_prototypes, student.head.num_slots) == (chosen["prototypes"], chosen["slots"])
    assert (out / "size_search.png").is_file() and (out / "history.json").is_file()
    assert main(["explain", str(out), "--steps", "10"]) == 0
    page = (out / "report" / "index.html").read_text()
    assert "Pool size search" in page and (out / "report" / "size_search.png").is_file()
    assert main([*args, "--prototypes", "4"]) == 1
    assert "drop one or the other" in capsys.readouterr().err


def test_the_default_sizes_follow_the_number_of_actions():
    """A many-dimension teacher gets a default pool and a search range that grow with it; the
    shipped teachers (at most 8 actions) keep theirs."""
    from torchrl_protopool.modules.shared_pwnet import default_size

    assert default_size(4) == (8, 2) and default_size(17) == (34, 2)
    assert SizeSearchConfig().candidates(4)[-1] == (64, 3)  # LunarLander: 4 … 64, as always
    sizes = sorted({p for p, _ in SizeSearchConfig().candidates(17)})
    assert sizes == [17, 34, 68, 136]  # up to 8 per dimension
    assert SizeSearchConfig(max_prototypes=40).candidates(17)[-1] == (34, 3)


def test_with_an_env_a_candidate_must_also_hold_against_the_teacher_in_it(teacher, dataset, tmp_path):
    """Offline is the fast filter; the env has the last word: a candidate within tolerance is
    played against the teacher, and counts only if it does not fall short there."""
    from torchrl_protopool import make_env
    from torchrl_protopool.training import ClosedLoopGate

    config = DistillConfig(epochs=4, freeze_last=1, val_fraction=0.5)
    lenient = FidelityGate(ratio=100.0, accuracy_gap=1.0, mse_gap=1.0)  # every candidate passes offline

    def search(gate: ClosedLoopGate, out: str) -> PoolSizeSearch:
        sizing = SizeSearchConfig(prototypes=(4, 8), slots=(2,), epochs=2, tolerance=lenient, closed_loop=gate,
                                  closed_loop_episodes=2)  # fmt: skip
        return PoolSizeSearch(teacher, dataset, config, sizing, out_dir=tmp_path / out, logger=None, progress=False,
                              env_factory=lambda: make_env("LunarLander-v3"))  # fmt: skip

    judged = search(ClosedLoopGate(max_episodes=4), "judged")
    judged.search()
    first = judged.candidates[0]
    assert first["within_tolerance"] == first["closed_loop"]["passed"]
    closed = first["closed_loop"]  # 2 episodes, and 2 more where they could not tell
    assert closed["episodes"] == 4 or (closed["episodes"] == 2 and closed["verdict"] != "inconclusive")
    impossible = search(ClosedLoopGate(ratio=5.0, max_episodes=2), "impossible")  # five times the teacher's return
    with pytest.warns(LowFidelityWarning, match="held in the env"):
        impossible.search()
    assert [c["closed_loop"]["passed"] for c in impossible.candidates] == [False, False]


def test_a_run_judged_in_the_env_warns_from_the_env_not_from_the_search(teacher, dataset, tmp_path):
    """No candidate within an impossible tolerance: without evaluation the search warns; with
    it, the only warning is the closed-loop gate's, and the record still says so."""
    import warnings

    from torchrl_protopool import make_env
    from torchrl_protopool.training import ClosedLoopGate
    from torchrl_protopool.workflows import distill_run

    impossible = FidelityGate(ratio=0.0, accuracy_gap=-1.0, mse_gap=-1.0)  # nothing short of perfect
    sizing = SizeSearchConfig(prototypes=(4,), slots=(2,), epochs=2, tolerance=impossible)
    config = DistillConfig(epochs=2, freeze_last=1, val_fraction=0.34)
    common = {"size": sizing, "logger": None, "progress": False, "env_factory": lambda: make_env("LunarLander-v3")}
    with pytest.warns(LowFidelityWarning, match="no pool up to P4-S2"):
        distill_run(tmp_path / "offline", teacher, dataset, config, **common)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        run = distill_run(tmp_path / "judged", teacher, dataset, config, eval_episodes=2,
                          closed_loop=ClosedLoopGate(max_episodes=2), **common)  # fmt: skip
    closed = run.metrics["closed_loop_gate"]
    lows = [str(w.message) for w in caught if issubclass(w.category, LowFidelityWarning)]
    assert lows == ([] if closed["passed"] else [closed["message"]])
    assert not any(c["within_tolerance"] for c in run.metrics["size_search"]["candidates"])
