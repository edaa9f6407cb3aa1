"""The arm registry: order, comparisons, file names, the derived refine arm, bad registrations."""

import pytest

from trajdiff import arms
from trajdiff.arms import Arm, register_arm


def test_present_arms_in_registry_order_with_their_refine_arms():
    assert arms.present(["vanilla", "constrained"]) == [
        "constrained",
        "vanilla",
        "uniform",
        "nearest",
        "constrained_proj",
        "vanilla_proj",
        "uniform_proj",
        "nearest_proj",
        "constrained_guided",
        "vanilla_guided",
        "constrained_guided_proj",
        "vanilla_guided_proj",
    ]
    assert [arms.root(a) for a in ("constrained_guided_proj", "vanilla_proj", "uniform_proj", "vanilla")] == [
        "constrained",
        "vanilla",
        "uniform",
        "vanilla",
    ]
    assert arms.get_arm("constrained_guided_proj").seeded and arms.get_arm("vanilla_guided_proj").sampling_time
    assert arms.sample_files(["uniform_proj", "vanilla", "constrained_proj"], [0, 2]) == [
        "vanilla-0",
        "vanilla-2",
        "constrained_proj-0",
        "constrained_proj-2",
        "uniform_proj",
    ]


def test_comparisons_follow_compare_with_among_present_arms_only():
    assert arms.comparisons(["constrained", "vanilla", "uniform"]) == [
        ("constrained", "uniform"),
        ("constrained", "vanilla"),
        ("vanilla", "uniform"),
    ]
    assert arms.comparisons(["constrained", "vanilla", "nearest", "uniform"]) == [
        ("constrained", "uniform"),
        ("constrained", "vanilla"),
        ("constrained", "nearest"),
        ("vanilla", "uniform"),
        ("vanilla", "nearest"),
        ("nearest", "uniform"),
    ]
    assert ("constrained_proj", "uniform_proj") in arms.comparisons(arms.present(["vanilla", "constrained"]))
    assert arms.comparisons(["constrained"]) == []


def test_registration_rules(monkeypatch):
    monkeypatch.setattr(arms, "ARMS", dict(arms.ARMS))
    with pytest.raises(ValueError, match="already registered"):
        register_arm(Arm("vanilla", "Other", "red", "model"))
    with pytest.raises(ValueError, match="letters, digits"):
        register_arm(Arm("bad name", "x", "red", "model"))
    with pytest.raises(ValueError, match="unknown arm 'nope'"):
        arms.get_arm("nope")
    register_arm(Arm("ablation", "Ablation", "red", "model", violation_term=True))
    with pytest.raises(ValueError, match="needs source 'model'"):
        Arm("retrieved_term", "x", "red", "retrieval", violation_term=True)
    with pytest.raises(ValueError, match="near_best needs source 'model'"):
        Arm("near_retrieval", "x", "red", "retrieval", near_best=0.01)
    with pytest.raises(ValueError, match="a gap >= 0"):
        Arm("near_negative", "x", "red", "model", near_best=-0.1)
    best = arms.get_arm("constrained_best")
    assert (
        best.trained
        and best.violation_term
        and best.near_best == 0.01
        and arms.get_arm("constrained").near_best is None
    )
    derived = arms.refined("ablation")
    assert derived.name == "ablation_proj" and derived.seeded and derived.label == "Ablation + proj."
    g = arms.guided("ablation")
    assert g.name == "ablation_guided" and g.seeded and g.sampling_time and g.compare_with == ("ablation",)
    # a new retrieval arm is a baseline every run has, with its projected arm
    register_arm(Arm("knn_tf", "k-NN by t_f", "red", "retrieval"))
    assert arms.baselines() == ["uniform", "nearest", "knn_tf"]
    assert {"knn_tf", "knn_tf_proj"} <= set(arms.present(["vanilla"])) and not arms.get_arm("knn_tf_proj").seeded
