"""The messages of bad inputs: each names the file, what is wrong and the DVC stage that writes it."""

from __future__ import annotations

import pandas as pd
import pytest

from trajdiff.cli import check_request, main
from trajdiff.infra.io import DataError, InputError, check_archive, producer, read_parquet


@pytest.mark.parametrize(
    ("path", "stage"),
    [
        ("data/tabletop/problems.parquet", "generate@tabletop"),
        ("gt/twocar/curve.parquet", "gt_violation@twocar"),
        ("models/tabletop/constrained-2.pt", "train@tabletop"),
        ("samples/val/tabletop/constrained_guided_proj-2.parquet", "sample@tabletop-constrained-2-val"),
        ("samples/test/twocar/vanilla-0.parquet", "sample@twocar-vanilla-0-test"),
        ("metrics/sample/test/twocar/uniform_proj.json", "sample_uniform@twocar-test"),
        ("tables/test/tabletop/warmstart.parquet", "warmstart@tabletop"),
        ("tables/val/twocar/table1.json", "evaluate@twocar-val"),
        ("README.md", None),
        ("/x/metadata/y.parquet", None),
    ],
)
def test_producer_names_the_stage_that_writes_a_path(path, stage):
    assert producer(path) == stage


def test_an_input_error_adds_the_stage_to_rerun_once():
    assert str(InputError("models/tabletop/vanilla-0.pt: trained for problem 'twocar'")).endswith(
        "(re-run its stage: dvc repro train@tabletop)"
    )
    assert str(InputError("x: see dvc repro generate@tabletop")) == "x: see dvc repro generate@tabletop"
    assert str(InputError("params.yaml: bad")) == "params.yaml: bad"


def test_read_parquet_names_a_missing_column_and_the_stage(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    path = tmp_path / "samples/val/tabletop/vanilla-0.parquet"
    path.parent.mkdir(parents=True)
    cols = {"problem_id": [0], "method": ["vanilla"], "model_seed": [0], "sample_idx": [0], "x": [[1.0]]}
    pd.DataFrame({**cols, "v": [0.1]}).to_parquet(path)
    rel = path.relative_to(tmp_path)
    with pytest.raises(DataError, match=r"lacks columns \['violation'\] .*dvc repro sample@tabletop-vanilla-0-val$"):
        read_parquet(rel)
    pd.DataFrame({**cols, "violation": [0.1]}).to_parquet(path)
    assert read_parquet(rel, required=["x"]).violation.tolist() == [0.1]
    with pytest.raises(DataError, match=r"lacks columns \['goal'\]"):
        read_parquet(rel, required=["goal"])
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 3] + bytes(len(data) // 3) + data[2 * (len(data) // 3) :])
    with pytest.raises(DataError, match="not a readable Parquet file .*dvc repro sample@tabletop-vanilla-0-val$"):
        read_parquet(rel)


def test_check_archive_finds_a_model_file_damaged_in_place(tmp_path, monkeypatch):
    import torch

    monkeypatch.chdir(tmp_path)
    path = tmp_path / "models/tabletop/vanilla-0.pt"
    path.parent.mkdir(parents=True)
    torch.save({"w": torch.arange(4096.0)}, path)
    check_archive(path.relative_to(tmp_path))  # intact
    data = path.read_bytes()
    n = len(data) // 3
    path.write_bytes(data[:n] + bytes(n) + data[2 * n :])
    torch.load(path, weights_only=True)  # torch itself does not notice
    with pytest.raises(DataError, match="fails its checksum; re-run its stage: dvc repro train@tabletop"):
        check_archive(path.relative_to(tmp_path))


def test_a_solve_request_larger_than_memory_is_refused_with_its_size(capsys):
    assert check_request(16, 161, None) is None
    msg = check_request(10**10, 161, None)
    assert msg.startswith("--samples 10000000000: needs at least ") and " GiB free here" in msg
    obstacles = [
        a for o in ("6.5 6.5 0.6", "7.5 5.2 0.5", "5.3 7.6 0.4", "8 8 0.3") for a in ["--obstacle", *o.split()]
    ]
    rc = main(["solve", "--problem", "tabletop", "--goal", "9", "9", *obstacles, "--samples", str(10**10), "--png", ""])
    assert rc == 2 and "--samples 10000000000: needs at least" in capsys.readouterr().err
