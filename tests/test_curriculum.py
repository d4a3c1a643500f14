"""The curriculum's scheduling rule (mist_torchrl.curriculum.scheduler) and its disagreement proxy."""

import pytest
import torch

from mist_torchrl.curriculum import boltzmann, choose_task, ensemble_disagreement, normalize_scores
from mist_torchrl.exploration.ensemble import EnsembleMLP


def test_normalisation_is_min_max_with_eps():
    norm = normalize_scores([2.0, 4.0, 3.0], eps=1e-6)
    assert norm[0] == 0 and norm.argmax() == 1
    assert torch.allclose(norm, torch.tensor([0.0, 2 / (2 + 1e-6), 1 / (2 + 1e-6)], dtype=torch.float64))
    assert torch.equal(normalize_scores([5.0, 5.0]), torch.zeros(2, dtype=torch.float64))  # equal: all zeros


def test_temperature_limits():
    scores = [0.3, 1.7, 0.9, 1.2]
    cold = boltzmann(scores, eta=1e-4)
    assert cold.argmax() == 1 and cold[1] > 1 - 1e-9  # eta -> 0: the argmax
    hot = boltzmann(scores, eta=1e6)
    assert torch.allclose(hot, torch.full((4,), 0.25, dtype=torch.float64), atol=1e-6)  # eta -> inf: uniform
    mid = boltzmann(scores, eta=0.1)
    assert torch.all(mid[[1, 3, 2, 0]].diff() < 0)  # harder tasks more likely, in order


def test_domain_randomisation_frequency_and_the_empty_buffer_rule():
    g = torch.Generator().manual_seed(0)
    scores, sizes = [0.0, 1.0, 0.5], [10, 10, 10]
    picks = [choose_task(scores, sizes, eta=1e-4, p_dr=0.3, generator=g) for _ in range(4000)]
    random_share = sum(c.mode == "random" for c in picks) / len(picks)
    assert abs(random_share - 0.3) < 0.03
    # eta -> 0: every Boltzmann pick is the hardest task; the random picks are uniform over the three
    assert all(c.task == 1 for c in picks if c.mode == "boltzmann")
    counts = torch.bincount(torch.tensor([c.task for c in picks if c.mode == "random"]), minlength=3)
    assert counts.min() > 0.8 * counts.float().mean()
    # any empty buffer: always random, whatever p_dr
    empty = [choose_task(scores, [10, 0, 10], eta=1e-4, p_dr=0.0, generator=g) for _ in range(300)]
    assert all(c.mode == "random" for c in empty) and {c.task for c in empty} == {0, 1, 2}
    none = [choose_task(scores, sizes, eta=1e-4, p_dr=0.0, generator=g) for _ in range(200)]
    assert all(c.mode == "boltzmann" and c.task == 1 for c in none)


def test_the_same_generator_seed_gives_the_same_choices():
    def run(seed):
        g = torch.Generator().manual_seed(seed)
        return [choose_task([0.1, 0.4, 0.2], [1, 1, 1], generator=g).task for _ in range(50)]

    assert run(3) == run(3) and run(3) != run(4)


@pytest.mark.parametrize("kwargs, message", [
    ({"scores": [], "buffer_sizes": []}, "non-empty 1-d"),
    ({"scores": [1.0, float("nan")], "buffer_sizes": [1, 1]}, "finite"),
    ({"scores": [1.0, 2.0], "buffer_sizes": [1]}, "one entry per task"),
    ({"scores": [1.0, 2.0], "buffer_sizes": [1, 1], "eta": 0.0}, "eta=0.0 is out of range"),
    ({"scores": [1.0, 2.0], "buffer_sizes": [1, 1], "p_dr": 1.5}, "p_dr=1.5 is out of range"),
])
def test_bad_arguments_are_named(kwargs, message):
    with pytest.raises(ValueError, match=message):
        choose_task(**kwargs)


def test_disagreement_is_the_trace_of_the_members_covariance():
    preds = torch.tensor([[[0.0, 1.0]], [[2.0, 1.0]], [[4.0, 1.0]]])  # 3 members, 1 sample, 2 dims
    assert torch.isclose(ensemble_disagreement(preds), torch.tensor(8 / 3))  # var of (0, 2, 4) + 0
    assert ensemble_disagreement(preds[:, :, 1:]) == 0


def test_the_curriculum_picks_the_pair_whose_members_disagree():
    """Two pairs with the same dynamics family: the ensemble fits pair A's transitions, pair B's state region is
    never seen. B's disagreement is the larger and the scheduler (eta -> 0, no randomisation) picks it; after the
    ensemble fits B too, both are low and the scores close."""
    torch.manual_seed(0)
    ens = EnsembleMLP(in_dim=3, out_dim=2, members=5, hidden=64, depth=2)
    opt = torch.optim.Adam(ens.parameters(), lr=3e-3)

    def pair(offset, n=512):
        s, a = torch.randn(n, 2) * 0.3 + offset, torch.randn(n, 1)
        return torch.cat([s, a], -1), s + 0.1 * a.tanh()

    (xa, ya), (xb, yb) = pair(0.0), pair(4.0)

    def fit(x, y, steps=400):
        for _ in range(steps):
            loss = (ens(x) - y).pow(2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()

    fit(xa, ya)
    with torch.no_grad():
        scores = torch.stack([ensemble_disagreement(ens(xa)), ensemble_disagreement(ens(xb))])
    assert scores[1] > 10 * scores[0], scores
    assert choose_task(scores, [512, 512], eta=1e-3, p_dr=0.0).task == 1
    fit(torch.cat([xa, xb]), torch.cat([ya, yb]))
    with torch.no_grad():
        after = torch.stack([ensemble_disagreement(ens(xa)), ensemble_disagreement(ens(xb))])
    assert after[1] < 0.2 * scores[1], (scores, after)
