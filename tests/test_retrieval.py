"""The nearest-neighbour retrieval baseline: the search, its ties and limits, its data, and the arm in the registry."""

from __future__ import annotations

import numpy as np
import pytest

from trajdiff import arms
from trajdiff.dataset.generate import load_split, normalisation_from
from trajdiff.modeling.sampler import nearest_samples, retrieval_index, samples_table
from trajdiff.problems import Normaliser, get_problem


class Toy:
    """Two physical parameters that are the condition features themselves; x = (t_f, u1, u2)."""

    name = "toy"

    def condition_features(self, p):
        return np.asarray(p, dtype=float)


# y in [0, 10] x [0, 2]: the normalised condition is (p0 / 10, p1 / 2)
NORM = Normaliser(x_lo=np.zeros(3), x_hi=np.full(3, 10.0), y_lo=np.zeros(2), y_hi=np.array([10.0, 2.0]))


def _training(ids=(10, 11, 12)):
    """Three training instances at normalised conditions (0, 0), (0.5, 0.5), (1, 1), with ids `ids`; two solutions
    of the first two (best t_f 2.0 and 1.5), one of the third (t_f 5.0), rows in no particular order."""
    a, b, c = ids
    x = np.array(
        [
            [4.0, 1.0, 1.0],  # b
            [5.0, 0.5, 0.5],  # c
            [3.0, 9.0, 9.0],  # a
            [1.5, 0.0, 0.0],  # b, its best
            [2.0, 7.0, 7.0],  # a, its best
        ]
    )
    p = np.array([[5.0, 1.0], [10.0, 2.0], [0.0, 0.0], [5.0, 1.0], [0.0, 0.0]])
    return x, p, np.array([b, c, a, b, a])


def test_a_query_near_the_second_instance_gets_its_best_training_solution():
    index = retrieval_index(Toy(), NORM, *_training())
    assert index.ids.tolist() == [10, 11, 12]
    assert index.x[:, 0].tolist() == [2.0, 1.5, 5.0]  # each instance's lowest t_f
    # (5.5, 1.1) -> (0.55, 0.55): 0.071 from (0.5, 0.5), 0.636 from (1, 1), 0.778 from (0, 0)
    x, nb, dist, per_sample = nearest_samples(Toy(), NORM, index, np.array([[5.5, 1.1]]), 1)
    assert x.tolist() == [[1.5, 0.0, 0.0]] and nb.tolist() == [11]
    assert dist[0] == pytest.approx(np.hypot(0.05, 0.05)) and per_sample > 0
    x, nb, dist, _ = nearest_samples(Toy(), NORM, index, np.array([[5.5, 1.1], [0.0, 0.2]]), 3)
    assert nb.tolist() == [11, 12, 10, 10, 11, 12]  # problem-major; sample_idx j = the j-th nearest
    assert x[:, 0].tolist() == [1.5, 5.0, 2.0, 2.0, 1.5, 5.0]
    assert np.all(np.diff(dist.reshape(2, 3), axis=1) >= 0)


def test_the_distance_is_taken_in_the_normalised_condition_space():
    index = retrieval_index(Toy(), NORM, *_training())
    # (2, 1.5): physically nearest to (0, 0) (2.5 vs 3.04), but (0.2, 0.75) is nearest to (0.5, 0.5) (0.39 vs 0.78)
    _, nb, _, _ = nearest_samples(Toy(), NORM, index, np.array([[2.0, 1.5]]), 1)
    assert nb.tolist() == [11]


@pytest.mark.parametrize("ids", [(10, 11, 12), (7, 3, 9)])
def test_equal_distances_go_to_the_lower_problem_id(ids):
    index = retrieval_index(Toy(), NORM, *_training(ids))
    # (2.5, 0.5) -> (0.25, 0.25): exactly 0.3536 from (0, 0) and from (0.5, 0.5)
    _, nb, dist, _ = nearest_samples(Toy(), NORM, index, np.array([[2.5, 0.5]]), 2)
    assert dist[0] == dist[1]
    assert nb.tolist() == sorted(ids[:2])


def test_equal_objectives_keep_the_first_solution_in_the_file():
    x = np.array([[2.0, 1.0, 1.0], [2.0, 3.0, 3.0], [1.0, 5.0, 5.0]])
    index = retrieval_index(Toy(), NORM, x, np.array([[0.0, 0.0], [0.0, 0.0], [5.0, 1.0]]), np.array([4, 4, 2]))
    assert index.ids.tolist() == [2, 4] and index.x.tolist() == [[1.0, 5.0, 5.0], [2.0, 1.0, 1.0]]


def test_more_candidates_than_training_instances_is_refused():
    index = retrieval_index(Toy(), NORM, *_training())
    with pytest.raises(ValueError, match="4 candidates per problem need 4 distinct training instances.*has 3"):
        nearest_samples(Toy(), NORM, index, np.array([[1.0, 1.0]]), 4)
    assert len(nearest_samples(Toy(), NORM, index, np.zeros((0, 2)), 3)[0]) == 0  # no problems: no candidates


def test_retrieval_on_real_data_returns_training_solutions(small_data):
    problem = get_problem("tabletop")
    norm = normalisation_from(problem, small_data["tabletop"])  # what the generate stage writes
    x, p, ids = load_split(problem, small_data["tabletop"], "train")
    index = retrieval_index(problem, norm, x, p, ids)
    assert len(index.ids) == len(np.unique(ids))
    # a training instance's own parameters: itself first (distance 0), with its best solution
    own = index.ids[1]
    p_own = p[np.flatnonzero(ids == own)[0]][None]
    cand, nb, dist, _ = nearest_samples(problem, norm, index, p_own, 3)
    assert nb[0] == own and dist[0] == 0.0 and len(set(nb.tolist())) == 3
    assert cand[0, 0] == x[ids == own, 0].min()
    train_rows = {tuple(r) for r in x}
    assert all(tuple(r) in train_rows for r in cand)
    table = samples_table(problem, cand, p_own, np.array([99]), n_samples=3, method="nearest", model_seed=0)
    assert table.column("sample_idx").to_pylist() == [0, 1, 2] and table.num_rows == 3


def test_the_arm_in_the_registry():
    arm = arms.get_arm("nearest")
    assert (arm.label, arm.source) == ("Nearest neighbour", "retrieval")
    assert arm.raw and arm.baseline and arm.reads_training_data and not arm.trained and not arm.seeded
    assert not arm.sampling_time and arms.root("nearest_proj") == "nearest"
    proj = arms.refined("nearest")
    assert proj.name == "nearest_proj" and proj.source == "refine" and proj.base == "nearest"
    assert "uniform_proj" in proj.compare_with and not proj.seeded and proj.sampling_time
    assert arms.baselines() == ["uniform", "nearest"]
    assert {a for a, x in arms.ARMS.items() if x.raw} == {
        "constrained",
        "vanilla",
        "uniform",
        "nearest",
        "constrained_x0",
        "constrained_both",
        "constrained_best",
    }
    have = arms.present(["vanilla", "constrained"])
    assert {"nearest", "nearest_proj"} <= set(have)
    assert arms.sample_files(["nearest_proj", "nearest"], [0, 1]) == ["nearest", "nearest_proj"]
    pairs = arms.comparisons(have)
    for pair in [
        ("constrained", "nearest"),
        ("vanilla", "nearest"),
        ("nearest", "uniform"),
        ("constrained_proj", "nearest_proj"),
        ("vanilla_proj", "nearest_proj"),
        ("nearest_proj", "uniform_proj"),
        ("nearest_proj", "nearest"),
    ]:
        assert pair in pairs
