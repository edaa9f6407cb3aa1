"""Model and checkpoint files are loaded weights-only: a crafted pickle is refused and runs nothing."""

import pytest
import torch

from trajdiff.diffusion.checkpoint import UnsafeModelFileError, load_checkpoint, save_checkpoint
from trajdiff.modeling.models import load_trained
from trajdiff.problems import get_problem


class _Payload:
    """Unpickling this calls open(marker, 'w'): proof that code ran."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _crafted(tmp_path):
    marker = tmp_path / "pwned"
    path = tmp_path / "model.pt"
    torch.save({"config": {}, "model": {}, "ema": _Payload(marker)}, path)
    return path, marker


def test_crafted_checkpoint_is_refused_and_runs_nothing(tmp_path):
    path, marker = _crafted(tmp_path)
    with pytest.raises(UnsafeModelFileError, match="model.pt"):
        load_checkpoint(path)
    assert not marker.exists()


def test_crafted_model_file_is_refused_by_the_sample_and_solve_route(tmp_path):
    path, marker = _crafted(tmp_path)
    with pytest.raises(UnsafeModelFileError, match="weights-only"):
        load_trained(path, get_problem("tabletop"), use_ema=True)
    assert not marker.exists()


def test_our_own_checkpoint_still_loads(tmp_path):
    state = {
        "model": {"w": torch.ones(2)},
        "generator": torch.Generator().manual_seed(0).get_state(),
        "state": {"step": 3, "history": [{"loss": 0.5}]},
        "extra_state": {"config_hash": "ab"},
        "scaler": None,
    }
    save_checkpoint(tmp_path / "ck.pt", state)
    back = load_checkpoint(tmp_path / "ck.pt")
    assert back["state"] == state["state"] and torch.equal(back["model"]["w"], state["model"]["w"])


def test_corrupt_or_stale_checkpoint_is_discarded_not_blocking(tmp_path):
    from trajdiff.diffusion.checkpoint import discard_stale_checkpoint

    ck = tmp_path / "ck.pt"
    ck.write_bytes(b"not a torch file")
    (tmp_path / ".ck.pt.tmp-123").write_bytes(b"half written")
    with pytest.warns(UserWarning, match="discarding unreadable checkpoint"):
        assert discard_stale_checkpoint(ck, "h1") is False
    assert not ck.exists() and not (tmp_path / ".ck.pt.tmp-123").exists()
    save_checkpoint(ck, {"extra_state": {"config_hash": "h1"}})
    assert discard_stale_checkpoint(ck, "h1") is True and ck.exists()
    with pytest.warns(UserWarning, match="its params differ"):
        assert discard_stale_checkpoint(ck, "h2") is False and not ck.exists()


def test_a_model_of_another_problem_or_size_is_refused_by_name(tmp_path):
    from trajdiff.modeling.models import IncompatibleModelError, check_model_file

    tabletop = get_problem("tabletop")
    lo = [0.0] * tabletop.x_dim
    good = {
        "config": {"problem": "tabletop", "problem_options": {"n_steps": 80, "radius_range": [0.3, 1.0]}},
        "normaliser": {"x_lo": lo, "y_lo": [0.0] * tabletop.cond_dim},
        "model": {},
        "ema": {},
    }
    check_model_file(good, tabletop, "m.pt")
    with pytest.raises(IncompatibleModelError, match="m.pt: trained for problem 'tabletop', not 'twocar'"):
        check_model_file(good, get_problem("twocar"), "m.pt")
    with pytest.raises(IncompatibleModelError, match="trained with problem options"):
        check_model_file(good, get_problem("tabletop", n_steps=40), "m.pt")
    with pytest.raises(IncompatibleModelError, match="lacks \\['ema'\\]"):
        check_model_file({k: v for k, v in good.items() if k != "ema"}, tabletop, "m.pt")


def test_a_truncated_missing_or_foreign_file_is_refused_naming_it(tmp_path):
    from trajdiff.diffusion.checkpoint import ModelFileError

    save_checkpoint(tmp_path / "ck.pt", {"w": torch.ones(3)})
    data = (tmp_path / "ck.pt").read_bytes()
    (tmp_path / "ck.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(ModelFileError, match="ck.pt: cannot be loaded: truncated or not a torch file"):
        load_checkpoint(tmp_path / "ck.pt")
    with pytest.raises(ModelFileError, match="nope.pt not found"):
        load_checkpoint(tmp_path / "nope.pt")
    (tmp_path / "data.parquet").write_bytes(b"PAR1" + bytes(64))
    with pytest.raises(UnsafeModelFileError, match="data.parquet: refused to load"):
        load_checkpoint(tmp_path / "data.parquet")


def test_the_refusal_names_the_global_without_torchs_advice_to_load_unsafely(tmp_path):
    path, marker = _crafted(tmp_path)
    with pytest.raises(UnsafeModelFileError) as err:
        load_checkpoint(path)
    msg = str(err.value)
    assert "Unsupported global: GLOBAL" in msg and "open" in msg
    assert "weights_only` set to `False`" not in msg and len(msg) < 300 and not marker.exists()
