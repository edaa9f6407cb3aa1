"""The README's record line: which stages' code or params changed since `dvc.lock` was written, as DVC computes it."""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from pathlib import PurePosixPath

from trajdiff.infra.io import rewrite_generated
from trajdiff.infra.logs import setup_logging

START, END = "<!-- record:start -->", "<!-- record:end -->"
NOT_RUN = "not run"  # the change list of a stage whose dvc.lock entry records no dependency


def _memoised(load):
    """DVC's params-file reader, answering each path from its first read (params.yaml parsed once, not per stage)."""
    seen: dict[str, object] = {}

    def read(path, fs, **kwargs):
        if path not in seen:
            seen[path] = load(path, fs, **kwargs)
        return seen[path]

    return read


def stage_changes(root=".") -> dict[str, list[str]]:
    """Stage -> what changed since dvc.lock recorded it, for every stage of dvc.yaml (in its order).

    DVC itself hashes the checkout (a file: md5 of its bytes; a directory: md5 of the JSON list of its files'
    md5s, ".dir" appended; params: the values) and compares with dvc.lock, dep by dep, without the repo's lock.
    Deps that are another stage's output (or hold one) are left out: they are data, absent from a checkout.

    Args:
        root: the project (holding .dvc/, dvc.yaml, dvc.lock, params.yaml).
    Returns:
        {stage name: changed dep paths, "<params file>:<key>" for params, "cmd" for a changed command; [NOT_RUN]
        for a stage whose lock entry records no dep; [] for a current stage}.
    """
    from unittest import mock

    from dvc.dependency import param
    from dvc.repo import Repo

    out: dict[str, list[str]] = {}
    with Repo(str(root)) as repo, mock.patch.object(param, "load_path", _memoised(param.load_path)):
        stages = list(repo.index.stages)
        outs = {PurePosixPath(str(o.def_path)) for s in stages for o in s.outs}
        data = {*outs, *(d for o in outs for d in o.parents)}  # a dep here, or under an output, is data
        for stage in stages:
            if stage.deps and not any(d.hash_info for d in stage.deps):
                out[stage.name] = [NOT_RUN]
                continue
            out[stage.name] = ["cmd"] if stage.cmd_changed else []
            for dep in stage.deps:
                path = PurePosixPath(str(dep.def_path))
                if path in data or any(d in outs for d in path.parents):
                    continue
                for state in dep.status().values():  # {str(dep): "modified"} or, for params, {str(dep): {key: ..}}
                    out[stage.name] += [f"{path}:{k}" for k in state] if isinstance(state, dict) else [str(path)]
    return out


def _grouped(names: list[str], every: list[str]) -> str:
    """'generate@* (2), sample@* (5 of 24), report': a kind with all its instances named whole, else counted."""
    total, picked = Counter(n.split("@")[0] for n in every), {}
    for name in names:
        picked.setdefault(name.split("@")[0], []).append(name)
    parts = []
    for kind, members in picked.items():
        if "@" not in members[0]:
            parts.append(kind)
        elif len(members) == total[kind]:
            parts.append(f"{kind}@* ({len(members)})")
        else:
            parts.append(", ".join(members) if len(members) <= 2 else f"{kind}@* ({len(members)} of {total[kind]})")
    return ", ".join(parts)


def render_record(changes: dict[str, list[str]]) -> str:
    """The README's record block for stage_changes' answer: one line, markers included.

    One line, because the README stays within 200 lines; it starts with the marker, so markdown reads it as raw HTML:
    a <p> paragraph of plain text (no backticks; `@*` is no emphasis).
    """
    every = list(changes)
    changed = [n for n, what in changes.items() if what and what != [NOT_RUN]]
    not_run = [n for n, what in changes.items() if what == [NOT_RUN]]
    text = "The record (dvc.lock) is current: every stage's code and params match it"
    if changed:
        text = (
            f"The record (dvc.lock) predates the code of {len(changed)} of {len(every)} stages: "
            f"{_grouped(changed, every)} (their code or params changed since the record run, so the committed "
            "results predate this code: a record run is owed, dvc repro and then a commit of dvc.lock, metrics, "
            "tables and reports)"
        )
    elif not_run:
        text = "The record (dvc.lock) is current for the code and params of every stage that has run"
    if not_run:
        verb = "has not run since it was" if len(not_run) == 1 else "have not run since they were"
        text += f"; {len(not_run)} {verb} added: {_grouped(not_run, every)}"
    return f"{START}<p>{text}.</p>{END}"


def record_block(root=".") -> str:
    """The record block for the project at root."""
    return render_record(stage_changes(root))


def replace_record(text: str, block: str) -> str:
    """text with its START ... END block (markers included) replaced by block; ValueError without one."""
    i, j = text.find(START), text.find(END)
    if i < 0 or j < i:
        raise ValueError(f"no {START} ... {END} block")
    return text[:i] + block + text[j + len(END) :]


def main(argv=None) -> int:
    """`python -m trajdiff.report.record --readme README.md`: refresh (or with --check, verify) the record line.

    Args:
        argv: the command line (sys.argv[1:] when None).
    Returns:
        0 on success; 1 when --check finds the line stale; 2 when the file has no record block.
    """
    ap = argparse.ArgumentParser(prog="python -m trajdiff.report.record", description=__doc__)
    ap.add_argument("--readme", default="README.md", help="the markdown file holding the record block")
    ap.add_argument("--root", default=".", help="the DVC project whose dvc.lock is checked")
    ap.add_argument("--check", action="store_true", help="only check that the line is true")
    args = ap.parse_args(argv)
    setup_logging()
    stale = f"the record line is not true of {args.root}/dvc.lock; run `make readme`"
    return rewrite_generated(
        args.readme, lambda text: replace_record(text, record_block(args.root)), check=args.check, stale=stale
    )


if __name__ == "__main__":
    sys.exit(main())
