"""dvc.lock describes the pipeline of dvc.yaml: an entry per live stage and no other, each with its command and outs."""

from __future__ import annotations

import yaml
from conftest import ROOT


def _pipeline() -> dict[str, tuple[str, list[str]]]:
    """Stage name -> (cmd, declared out paths), as DVC's API computes them from dvc.yaml and params.yaml."""
    from dvc.repo import Repo

    with Repo(str(ROOT)) as repo:
        return {s.addressing: (s.cmd, sorted(str(o.def_path) for o in s.outs)) for s in repo.index.stages}


def test_lock_holds_exactly_the_live_stages():
    lock = yaml.safe_load((ROOT / "dvc.lock").read_text())["stages"]
    live = _pipeline()
    assert sorted(set(lock) - set(live)) == [], "dvc.lock entries of stages dvc.yaml no longer has"
    assert sorted(set(live) - set(lock)) == [], "stages without a dvc.lock entry"
    for name, (cmd, outs) in live.items():
        assert lock[name]["cmd"] == cmd, name
        assert sorted(o["path"] for o in lock[name].get("outs", [])) == outs, name


def test_every_split_sample_entry_names_only_its_own_split():
    lock = yaml.safe_load((ROOT / "dvc.lock").read_text())["stages"]
    samples = [n for n in lock if n.startswith("sample")]
    assert samples and all(n.endswith(("-val", "-test")) for n in samples)
    for name in samples:
        split = name.rsplit("-", 1)[1]
        assert all(f"/{split}/" in o["path"] and "md5" in o for o in lock[name]["outs"]), name
