"""The README's record line is true of dvc.lock: it names every stage whose code or params changed since the record.

DVC hashes each dependency: a file's md5 is that of its bytes, a directory's that of the JSON list of its files'
md5s. A stage whose code changes after the record run makes the line false (the check fails) until `make readme`
names it, and stays named until the next record run.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
from pathlib import Path

import yaml

from trajdiff.report.record import END, NOT_RUN, START, main, render_record, stage_changes

ROOT = Path(__file__).resolve().parents[1]


def _block(text: str) -> str:
    return text[text.index(START) : text.index(END) + len(END)]


def _line_is_true(root: Path, changes: dict[str, list[str]] | None = None) -> bool:
    """The staleness check: the README's record block is the one stage_changes gives for the project at root."""
    readme = (root / "README.md").read_text(encoding="utf-8")
    assert readme.count(START) == 1 and readme.count(END) == 1
    return _block(readme) == render_record(stage_changes(root) if changes is None else changes)


def _dvc_project(root: Path) -> None:
    """Make root a git + DVC project whose DVC state (hash cache) stays under it."""
    (root / ".dvc").mkdir(parents=True, exist_ok=True)
    (root / ".dvc" / "config").write_text(f"[core]\n    analytics = false\n    site_cache_dir = {root / '.site'}\n")
    subprocess.run(["git", "init", "-q", str(root)], check=True)


def _md5(path: Path) -> str:
    return hashlib.md5(path.read_bytes()).hexdigest()


def _dir_md5(path: Path) -> str:
    """DVC's directory hash, by hand: md5 of the JSON list of {md5, relpath} of its files, sorted by relpath."""
    files = sorted(p for p in path.rglob("*") if p.is_file() and "__pycache__" not in p.parts)
    listing = [{"md5": _md5(f), "relpath": f.relative_to(path).as_posix()} for f in files]
    return hashlib.md5(json.dumps(listing, sort_keys=True).encode()).hexdigest() + ".dir"


def test_the_readme_record_line_is_true_of_the_checkout():
    assert _line_is_true(ROOT), "the README's record line is not true of dvc.lock: run `make readme`"


def _copy_of_the_project(tmp_path: Path) -> Path:
    """What stage_changes reads, copied: the pipeline, its lock and params, the README, the code trees."""
    root = tmp_path / "project"
    root.mkdir()
    for name in ("dvc.yaml", "dvc.lock", "params.yaml", "README.md", ".dvcignore"):
        shutil.copy2(ROOT / name, root / name)
    for tree in ("src", "stages"):
        shutil.copytree(ROOT / tree, root / tree, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    _dvc_project(root)
    return root


def _record_run(root: Path) -> None:
    """What a record run (`dvc repro`) leaves in dvc.lock for code and params: every stage's deps hashed anew by
    DVC's own save, the data deps and outs kept as they were; one write of the lock file."""
    from dvc.repo import Repo
    from dvc.stage.serialize import to_single_stage_lockfile

    with Repo(str(root)) as repo:
        entries = {}
        for stage in repo.index.stages:
            stage.save_deps(allow_missing=True)  # the data deps are absent: their recorded hashes stay
            entries[stage.name] = json.loads(json.dumps(to_single_stage_lockfile(stage)))
    (root / "dvc.lock").write_text(yaml.safe_dump({"schema": "2.0", "stages": entries}, sort_keys=False))


def test_a_code_edit_after_the_record_makes_the_line_false_until_it_is_regenerated(tmp_path):
    root = _copy_of_the_project(tmp_path)
    assert stage_changes(root) == stage_changes(ROOT)  # the copy holds every code dep the checkout's answer needs
    _record_run(root)
    lock = yaml.safe_load((root / "dvc.lock").read_text())["stages"]
    deps = {d["path"]: d["md5"] for d in lock["generate@tabletop"]["deps"]}
    assert deps["stages/generate.py"] == _md5(root / "stages" / "generate.py")  # DVC's file hash: md5 of the bytes
    assert deps["src/trajdiff/problems"] == _dir_md5(root / "src" / "trajdiff" / "problems")
    readme, args = root / "README.md", ["--readme", str(root / "README.md"), "--root", str(root)]
    assert main(args) == 0 and "is current: every stage's code and params match it." in _block(readme.read_text())

    with open(root / "stages" / "generate.py", "a", encoding="utf-8") as f:
        f.write("# an edit after the record run\n")
    changes = stage_changes(root)
    assert {n: what for n, what in changes.items() if what} == {
        "generate@tabletop": ["stages/generate.py"],
        "generate@twocar": ["stages/generate.py"],
    }
    assert not _line_is_true(root, changes)  # the README still says the record is current: the check fails
    before = readme.read_text()
    assert main([*args, "--check"]) == 1 and readme.read_text() == before  # and so does `--check`, writing nothing
    assert main(args) == 0  # `make readme`
    assert f"predates the code of 2 of {len(lock)} stages: generate@* (2)" in _block(readme.read_text())
    assert _line_is_true(root, changes)


TINY_FILES = {"gen.py": "print('gen')\n", "lib/x.py": "X = 1\n", "lib/sub/y.py": "Y = 2\n", "use.py": ""}
TINY_STAGES = {
    "gen": {
        "foreach": ["a", "b"],
        "do": {
            "cmd": "python gen.py ${item}",
            "deps": ["gen.py", "lib"],
            "params": ["size.${item}"],
            "outs": ["out/${item}"],
        },
    },
    "use": {"cmd": "python use.py", "deps": ["use.py", "out"], "outs": ["result.txt"]},  # "out" holds gen's outputs
    "late": {"cmd": "python use.py late", "deps": ["use.py"], "outs": ["late.txt"]},  # added after the record run
}


def _hand_dep(root: Path, path: str) -> dict:
    """A dvc.lock dep entry written by hand: hashlib's md5 of a file's bytes, _dir_md5 of a directory."""
    p = root / path
    if p.is_file():
        return {"path": path, "hash": "md5", "md5": _md5(p), "size": p.stat().st_size}
    files = [f for f in p.rglob("*") if f.is_file()]
    return {
        "path": path,
        "hash": "md5",
        "md5": _dir_md5(p),
        "size": sum(f.stat().st_size for f in files),
        "nfiles": len(files),
    }


def _tiny_project(root: Path) -> None:
    """TINY_STAGES over TINY_FILES, params size.a = 1 and size.b = 2, and a dvc.lock written by hand (no `late`)."""
    for name, text in TINY_FILES.items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_text(text)
    (root / "dvc.yaml").write_text(yaml.safe_dump({"stages": TINY_STAGES}, sort_keys=False))
    (root / "params.yaml").write_text(yaml.safe_dump({"size": {"a": 1, "b": 2}}))
    lock = {
        f"gen@{i}": {
            "cmd": f"python gen.py {i}",
            "deps": [_hand_dep(root, "gen.py"), _hand_dep(root, "lib")],
            "params": {"params.yaml": {f"size.{i}": n}},
            "outs": [{"path": f"out/{i}", "hash": "md5", "md5": f"{n:032x}.dir"}],  # data: never in the checkout
        }
        for i, n in (("a", 1), ("b", 2))
    }
    lock["use"] = {
        "cmd": "python use.py",
        "deps": [_hand_dep(root, "use.py"), {"path": "out", "hash": "md5", "md5": f"{3:032x}.dir"}],
        "outs": [{"path": "result.txt", "hash": "md5", "md5": f"{4:032x}"}],
    }
    (root / "dvc.lock").write_text(yaml.safe_dump({"schema": "2.0", "stages": lock}, sort_keys=False))
    _dvc_project(root)


def test_dvc_hashes_a_file_dep_as_the_md5_of_its_bytes_and_a_directory_as_its_listing(tmp_path):
    _tiny_project(tmp_path)
    # hashlib's md5 of the bytes (and the hand-made listing hash of lib/) is what DVC finds in the checkout
    assert stage_changes(tmp_path) == {"gen@a": [], "gen@b": [], "use": [], "late": [NOT_RUN]}
    assert render_record(stage_changes(tmp_path)) == (
        f"{START}<p>The record (dvc.lock) is current for the code and params of every stage that has run; 1 has not"
        f" run since it was added: late.</p>{END}"
    )
    (tmp_path / "params.yaml").write_text(yaml.safe_dump({"size": {"a": 1, "b": 3}}))  # params: by value, per key
    (tmp_path / "lib" / "sub" / "y.py").write_text("Y = 3\n")
    (tmp_path / "use.py").write_text("# the consumer's code\n")
    changes = stage_changes(tmp_path)
    assert changes == {"gen@a": ["lib"], "gen@b": ["lib", "params.yaml:size.b"], "use": ["use.py"], "late": [NOT_RUN]}
    assert "predates the code of 3 of 4 stages: gen@* (2), use (their" in render_record(changes)
    changes["gen@a"] = []
    assert "stages: gen@b, use (their" in render_record(changes)
