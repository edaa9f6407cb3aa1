"""dvc.lock describes the pipeline of dvc.yaml: an entry per live stage and no other, each with its command and outs.

A stage added after the committed default run has a placeholder entry until `make run` writes its real one: its
command and out paths, no hashes, no deps or params (DVC reads it as a stage that has not run). Only the stages of
NOT_YET_RUN may have one.
"""

from __future__ import annotations

import yaml
from conftest import ROOT

# added after the committed default run: sample_nearest and time_to_solution, and constrained_both's sample stages
# (in the default variants since 2026-12-25)
NOT_YET_RUN = (
    "sample_nearest@",
    "time_to_solution@",
    "sample@tabletop-constrained_both-",
    "sample@twocar-constrained_both-",
)


def _pipeline() -> dict[str, tuple[str, list[str]]]:
    """Stage name -> (cmd, declared out paths), as DVC's API computes them from dvc.yaml and params.yaml."""
    from dvc.repo import Repo

    with Repo(str(ROOT)) as repo:
        return {s.addressing: (s.cmd, sorted(str(o.def_path) for o in s.outs)) for s in repo.index.stages}


def _placeholder(entry: dict) -> bool:
    """A lock entry of a stage that has not run: no hash of any out, no deps, no params."""
    return not entry.get("deps") and not entry.get("params") and not any("md5" in o for o in entry.get("outs", []))


def test_lock_holds_exactly_the_live_stages():
    lock = yaml.safe_load((ROOT / "dvc.lock").read_text())["stages"]
    live = _pipeline()
    assert sorted(set(lock) - set(live)) == [], "dvc.lock entries of stages dvc.yaml no longer has"
    assert sorted(set(live) - set(lock)) == [], "stages without a dvc.lock entry"
    for name, (cmd, outs) in live.items():
        assert lock[name]["cmd"] == cmd, name
        assert sorted(o["path"] for o in lock[name].get("outs", [])) == outs, name


def test_only_the_stages_added_since_the_run_have_placeholders():
    lock = yaml.safe_load((ROOT / "dvc.lock").read_text())["stages"]
    placeholders = [n for n, e in lock.items() if _placeholder(e)]
    assert [n for n in placeholders if not n.startswith(NOT_YET_RUN)] == []
    for name, entry in lock.items():
        if name not in placeholders:  # a stage that ran: every out hashed, its deps recorded
            assert entry.get("deps") and all("md5" in o for o in entry.get("outs", [])), name


def test_every_split_sample_entry_names_only_its_own_split():
    lock = yaml.safe_load((ROOT / "dvc.lock").read_text())["stages"]
    samples = [n for n in lock if n.startswith("sample")]
    assert samples and all(n.endswith(("-val", "-test")) for n in samples)
    for name in samples:
        split = name.rsplit("-", 1)[1]
        ran = not _placeholder(lock[name])
        assert all(f"/{split}/" in o["path"] and ("md5" in o or not ran) for o in lock[name]["outs"]), name
