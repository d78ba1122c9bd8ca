"""k-means initialisation and prototype projection."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from sklearn.cluster import KMeans

from torchrl_protopool import DistillConfig, Distiller, SharedPWNet
from torchrl_protopool.data import action_groups
from torchrl_protopool.training import init_prototypes, kmeans_centroids, nearest_states, push_prototypes


def test_kmeans_clusters_each_actions_own_states(dataset):
    centroids = kmeans_centroids(dataset, num_slots=2, seed=0)
    labels = dataset.labels()
    latents = dataset.all_rows["latent"].as_subclass(torch.Tensor)
    assert centroids.shape == (4, 2, 64)
    for action in range(4):
        own = latents[labels == action].numpy().astype(np.float64)
        expected = KMeans(n_clusters=2, n_init=10, random_state=0).fit(own).cluster_centers_
        torch.testing.assert_close(centroids[action], torch.as_tensor(expected, dtype=torch.float32))


def test_init_interleaves_and_fills(dataset, teacher):
    student = SharedPWNet(teacher, num_prototypes=10, num_slots=2)
    init_prototypes(student.head, dataset, "kmeans", seed=0)
    centroids = kmeans_centroids(dataset, 2, seed=0)
    protos = student.head.prototypes.detach()
    # first slot of every action, then second slot of every action
    torch.testing.assert_close(protos[:4], centroids[:, 0])
    torch.testing.assert_close(protos[4:8], centroids[:, 1])
    # M > K·N: the rest are real training latents
    latents = dataset.all_rows["latent"].as_subclass(torch.Tensor)
    for p in protos[8:]:
        assert (latents == p).all(-1).any()


def test_continuous_groups_use_mean_magnitude():
    actions = torch.tensor([[0.1, -0.9], [0.9, 0.0], [-0.8, 0.1], [0.0, 0.2]])
    groups = action_groups(actions, discrete=False, num_actions=2)
    # mean |a| = (0.45, 0.3): dimension 0 → rows 1, 2; dimension 1 → row 0
    assert groups[0].tolist() == [1, 2] and groups[1].tolist() == [0]


def test_too_few_states_for_slots(continuous_dataset, continuous_teacher):
    student = SharedPWNet(continuous_teacher, 4, num_slots=len(continuous_dataset) + 1)
    with pytest.raises(ValueError, match="fewer than num_slots"):
        init_prototypes(student.head, continuous_dataset, "kmeans")


def test_an_action_with_too_few_states_is_topped_up_not_refused(dataset, teacher):
    """A discrete action the teacher takes once (or a bang-bang dimension) still gets its
    slots' prototypes: k-means never raises for a valid teacher."""
    labels = dataset.labels()
    rare = int(torch.bincount(labels, minlength=4).argmin())
    rows = torch.cat([(labels != rare).nonzero().reshape(-1), (labels == rare).nonzero().reshape(-1)[:1]])
    with pytest.warns(UserWarning, match=f"action {rare} has 1 state"):
        centroids = kmeans_centroids(dataset, 3, seed=0, rows=rows)
    assert centroids.shape == (4, 3, dataset.meta["latent_dim"]) and torch.isfinite(centroids).all()


def test_a_saturated_dimension_groups_every_state():
    bang_bang = torch.tensor([[0.4, -0.2], [-0.4, 0.3], [0.4, 0.1], [-0.4, 0.0]])
    groups = action_groups(bang_bang, discrete=False, num_actions=2)
    assert groups[0].tolist() == [0, 1, 2, 3] and groups[1].tolist() == [0, 1]
    # a TD3 actor's tanh-scaled bound (0.39999998 in float32) 3,000 times: the float mean
    # rounds above every value, so a comparison with it would keep no state
    at_bound = torch.tensor([[0.39999998], [-0.39999998], [0.39999998]]).repeat(1000, 1)
    assert bool(at_bound.abs().mean(0) > at_bound.abs().max())
    assert len(action_groups(at_bound, discrete=False, num_actions=1)[0]) == 3000


def test_projection_moves_prototypes_onto_nearest_rows(dataset, teacher):
    torch.manual_seed(0)
    student = SharedPWNet(teacher, 8, 2)
    head = student.head
    latents = dataset.all_rows["latent"].as_subclass(torch.Tensor)
    brute = head.sq_distance(latents).detach().argmin(0)  # nearest row to each prototype, in φ space
    idx_small, _ = nearest_states(head, dataset, chunk_size=37)
    index = push_prototypes(head, dataset, chunk_size=100_000)
    assert torch.equal(index, idx_small) and torch.equal(index, brute)  # chunking does not change it
    assert torch.equal(head.prototypes.detach(), latents[index])  # prototypes are real rows
    assert torch.equal(head.prototype_index, index)


def test_aligned_assignment_starts_each_slot_on_its_own_centroid(dataset, teacher):
    def start(align):
        student = SharedPWNet(teacher, 6, 2)
        Distiller(student, dataset, DistillConfig(align_assignment=align), logger=None).restore(resume=False)
        return student.head

    aligned, plain = start(True), start(False)
    assert torch.equal(aligned.prototypes, plain.prototypes)  # the same k-means prototypes
    bump = aligned.assignment_logits - plain.assignment_logits
    expected = torch.zeros(4, 6, 2)
    for m in range(6):  # prototype m = k·N + n is action n's k-th centroid; slot (1, 1) and (3, 1) have none
        expected[m % 4, m, m // 4] = 1.0
    torch.testing.assert_close(bump, expected)


def test_more_prototypes_than_states_is_explained(dataset):
    from torchrl_protopool import SharedPWNet, make_env, wrap_teacher
    from torchrl_protopool.teachers import load_demo_teacher

    env = make_env("LunarLander-v3")
    head = SharedPWNet(wrap_teacher(load_demo_teacher(env), env=env), len(dataset) + 50, 1).head
    with pytest.raises(ValueError, match=r"cannot be .* distinct training states"):
        init_prototypes(head, dataset, "kmeans", 0)
