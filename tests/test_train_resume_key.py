"""Resume keys: a checkpoint resumes only for the same params, data, curve and code, else training starts afresh."""

import pytest
import torch
from conftest import fit

from trajdiff.diffusion.checkpoint import (
    discard_stale_checkpoint,
    load_checkpoint,
    resume_key,
    save_checkpoint,
    training_code_sha256,
)
from trajdiff.diffusion.denoiser import ResMLP
from trajdiff.diffusion.schedule import DDPMSchedule
from trajdiff.infra.digests import sources_sha256, tree_sha256

D, DY, K = 6, 2, 20


def dataset(seed):
    g = torch.Generator().manual_seed(seed)
    y = torch.rand(32, DY, generator=g)
    return torch.tanh(y @ torch.ones(DY, D) + 0.1 * torch.randn(32, D, generator=g)), y


def model():
    torch.manual_seed(0)
    return ResMLP(dim=D, cond_dim=DY, width=16, n_blocks=1, cond_hidden=(8, 16))


def train(data, *, key, path=None, max_steps=None):
    m = model()
    out = fit(
        m,
        DDPMSchedule(n_steps=K),
        x_train=data[0],
        y_train=data[1],
        epochs=2,
        batch_size=8,
        log_every=2,
        checkpoint_path=path,
        max_steps=max_steps,
        extra_state={"resume_key": key},
    )
    return m, out


def same_weights(a, b):
    return all(torch.equal(p, q) for p, q in zip(a.state_dict().values(), b.state_dict().values()))


A, B = dataset(0), dataset(1)
KEY_A = resume_key(params="cfg", data=(*A, None, None))


def test_checkpoint_of_data_a_is_not_resumed_for_data_b(tmp_path):
    path = str(tmp_path / "ck.pt")
    train(A, key=KEY_A, path=path, max_steps=3)  # interrupted run on data A
    assert load_checkpoint(path)["extra_state"]["resume_key"] == KEY_A
    key_b = resume_key(params="cfg", data=(*B, None, None))
    assert key_b["data"] != KEY_A["data"] and {k: v for k, v in key_b.items() if k != "data"} == {
        k: v for k, v in KEY_A.items() if k != "data"
    }
    with pytest.warns(UserWarning, match=r"its data differ; training starts afresh") as rec:
        assert discard_stale_checkpoint(path, key_b) is False
    assert not any(w in str(rec[0].message) for w in ("params", "curve", "code"))
    assert not (tmp_path / "ck.pt").exists()
    fresh_b, out = train(B, key=key_b, path=path)  # the stage trains data B from scratch
    ref_b, ref = train(B, key=key_b)
    assert same_weights(fresh_b, ref_b) and out["history"] == ref["history"]


def test_unchanged_inputs_resume_bit_identically(tmp_path):
    path = str(tmp_path / "ck.pt")
    train(A, key=KEY_A, path=path, max_steps=3)
    again = resume_key(params="cfg", data=(*A, None, None))
    assert again == KEY_A and discard_stale_checkpoint(path, again) is True
    resumed, out = train(A, key=again, path=path)
    ref, ref_out = train(A, key=KEY_A)
    assert out["steps"] == ref_out["steps"] == 8 and same_weights(resumed, ref)
    assert out["history"] == ref_out["history"]


@pytest.mark.parametrize("part", ["params", "curve", "code"])
def test_each_other_part_of_the_key_is_named_when_it_differs(tmp_path, part):
    c1, c2 = tmp_path / "c1.parquet", tmp_path / "c2.parquet"
    c1.write_bytes(b"curve one")
    c2.write_bytes(b"curve two")
    base = dict(params="cfg", data=(*A, None, None), curve=c1, code="code-1")
    other = {**base, **{"params": dict(params="cfg2"), "curve": dict(curve=c2), "code": dict(code="code-2")}[part]}
    path = tmp_path / "ck.pt"
    save_checkpoint(path, {"extra_state": {"resume_key": resume_key(**base)}})
    with pytest.warns(UserWarning, match=rf"its {part} differ"):
        assert discard_stale_checkpoint(path, resume_key(**other)) is False
    assert not path.exists()


def test_a_checkpoint_without_a_resume_key_is_discarded(tmp_path):
    path = tmp_path / "ck.pt"
    save_checkpoint(path, {"extra_state": {"config_hash": "cfg"}})
    with pytest.warns(UserWarning, match="no resume key"):
        assert discard_stale_checkpoint(path, KEY_A) is False


def test_code_and_tree_hashes_follow_the_contents(tmp_path):
    (tmp_path / "pkg").mkdir()
    (tmp_path / "pkg" / "a.py").write_text("x = 1\n")
    (tmp_path / "pkg" / "notes.txt").write_text("not code")
    h1, t1 = sources_sha256([tmp_path / "pkg"], root=tmp_path), tree_sha256(tmp_path / "pkg")
    (tmp_path / "pkg" / "notes.txt").write_text("still not code")
    assert sources_sha256([tmp_path / "pkg"], root=tmp_path) == h1 and tree_sha256(tmp_path / "pkg") != t1
    (tmp_path / "pkg" / "a.py").write_text("x = 2\n")
    assert sources_sha256([tmp_path / "pkg"], root=tmp_path) != h1
    assert len(training_code_sha256()) == 64 and training_code_sha256() == KEY_A["code"]
