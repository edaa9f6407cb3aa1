"""The project's DVC remote `storage`: unset, push/pull/get fail with how to set it; set, a clone pulls the models."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml
from conftest import BIN, ROOT
from conftest import run_cmd as _run

DVC = str(BIN / "dvc")
HINT = "dvc remote modify --local storage url"  # what the placeholder url of .dvc/config makes DVC print
GIT_ID = dict(GIT_AUTHOR_NAME="t", GIT_AUTHOR_EMAIL="t@t", GIT_COMMITTER_NAME="t", GIT_COMMITTER_EMAIL="t@t")


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _cache_object(*, cache: Path, md5: str) -> Path:
    """A DVC 3 cache (or remote) object: files/md5/<2 hex>/<rest>, `.dir` kept for a directory's manifest."""
    return cache / "files" / "md5" / md5[:2] / md5[2:]


def _record_models(*, repo: Path, cache: Path) -> dict[str, str]:
    """sha256 by path of every model file that the repo's dvc.lock records, read from the cache the run wrote."""
    lock = yaml.safe_load((repo / "dvc.lock").read_text())
    models = {}
    for name, stage in lock["stages"].items():
        for out in stage.get("outs", []) if name.startswith("train@") else []:
            if not out["path"].startswith("models/"):
                continue
            assert out["md5"].endswith(".dir"), f"{out['path']} was expected to be a directory output: {out}"
            for entry in json.loads(_cache_object(cache=cache, md5=out["md5"]).read_text()):
                models[f"{out['path']}/{entry['relpath']}"] = _sha256(_cache_object(cache=cache, md5=entry["md5"]))
    return models


def _with_project_config(*, project: dict, dest: Path) -> Path:
    """A git clone of the smoke project that commits this repository's .dvc/config and reads the run's DVC cache."""
    proj, env = project["dir"], project["env"]
    _run(["git", "clone", "-q", str(proj), str(dest)], dest.parent, env)
    shutil.copy(ROOT / ".dvc" / "config", dest / ".dvc" / "config")
    _run(["git", "add", ".dvc/config"], dest, env)
    _run(["git", "commit", "-qm", "the project's DVC config"], dest, env)
    _run([DVC, "cache", "dir", "--local", str(proj / ".dvc" / "cache")], dest, env)
    return dest


@pytest.mark.slow
def test_a_fresh_clone_pulls_the_smoke_runs_models_byte_identical(project, tmp_path):
    env = project["env"]
    record = _with_project_config(project=project, dest=tmp_path / "record")
    models = _record_models(repo=record, cache=project["dir"] / ".dvc" / "cache")
    assert models, "the smoke run's dvc.lock records no model file under models/"
    targets = sorted({path.rsplit("/", 1)[0] for path in models})  # models/<problem>: the train stages' outputs
    remote = tmp_path / "storage"
    _run([DVC, "remote", "modify", "--local", "storage", "url", str(remote)], record, env)
    _run([DVC, "push", *targets], record, env)

    fresh = tmp_path / "fresh"
    _run(["git", "clone", "-q", str(record), str(fresh)], tmp_path, env)
    assert not any((fresh / path).exists() for path in models), "git itself carried a model file"
    _run([DVC, "remote", "modify", "--local", "storage", "url", str(remote)], fresh, env)
    _run([DVC, "pull", *targets], fresh, env)
    pulled = {
        path.relative_to(fresh).as_posix(): _sha256(path)
        for target in targets
        for path in (fresh / target).rglob("*")
        if path.is_file()
    }
    assert pulled == models, f"pulled models differ from the run's:\npulled {pulled}\nrun    {models}"

    one = sorted(models)[0]  # `dvc get` from a git URL (its clone has no .dvc/config.local) with the url given inline
    get = [DVC, "get", f"file://{record}", one, "--remote-config", f"url={remote}"]
    shown = _run([*get, "--show-url"], tmp_path, env).strip()
    assert shown.startswith(str(remote)), f"dvc get would read {one} from {shown}, not from the remote {remote}"
    _run([*get, "-o", str(tmp_path / "got.pt")], tmp_path, env)
    assert _sha256(tmp_path / "got.pt") == models[one], f"dvc get returned other bytes than the run's {one}"


def _tree(root: Path) -> set[str]:
    return {p.relative_to(root).as_posix() for p in root.rglob("*") if ".dvc/tmp" not in p.as_posix()}


@pytest.mark.parametrize("command", ["push", "pull", "get"])
def test_the_unset_remote_fails_naming_how_to_set_it(command, tmp_path):
    env = dict(os.environ, PATH=f"{BIN}:{os.environ['PATH']}", **GIT_ID)
    repo = tmp_path / "repo"
    repo.mkdir()
    _run(["git", "init", "-q", "-b", "main"], repo, env)
    _run([DVC, "init", "-q"], repo, env)
    shutil.copy(ROOT / ".dvc" / "config", repo / ".dvc" / "config")
    (repo / "model.pt").write_bytes(b"weights")
    _run([DVC, "add", "-q", "model.pt"], repo, env)
    _run(["git", "add", "."], repo, env)
    _run(["git", "commit", "-qm", "a model"], repo, env)
    if command == "pull":
        (repo / "model.pt").unlink()
        shutil.rmtree(repo / ".dvc" / "cache")
    before = _tree(tmp_path)
    get = [DVC, "get", f"file://{repo}", "model.pt", "-o", str(tmp_path / "got.pt")]
    cmd = get if command == "get" else [DVC, command]
    out = subprocess.run(cmd, cwd=repo, env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode != 0, f"`dvc {command}` with the placeholder remote succeeded:\n{out.stdout}\n{out.stderr}"
    assert HINT in out.stderr, f"`dvc {command}` did not say how to set the remote:\n{out.stderr}"
    assert _tree(tmp_path) <= before, f"`dvc {command}` wrote {sorted(_tree(tmp_path) - before)}"
