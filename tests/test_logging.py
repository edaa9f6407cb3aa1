"""Logging: the library logs instead of printing; setup_logging sends records and warnings to stderr once."""

import re
import subprocess
import sys
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src" / "trajdiff"


def test_setup_logging_sends_records_and_warnings_to_stderr_once():
    code = (
        "import logging, warnings\n"
        "from trajdiff.infra.logs import setup_logging\n"
        "setup_logging(); setup_logging()\n"
        "logging.getLogger('trajdiff.x').info('hello %s', 'there')\n"
        "logging.getLogger('trajdiff.x').debug('not shown')\n"
        "logging.getLogger('other.lib').info('quiet library')\n"
        "warnings.warn('careful now')\n"
        "print('result')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout == "result\n"
    assert out.stderr.count("INFO trajdiff.x: hello there") == 1  # one handler however often it is called
    assert "not shown" not in out.stderr and "quiet library" not in out.stderr
    assert "WARNING py.warnings" in out.stderr and "careful now" in out.stderr


def test_the_library_does_not_print_except_the_cli_result():
    prints = []
    for path in SRC.rglob("*.py"):
        for i, line in enumerate(path.read_text().splitlines(), 1):
            if re.search(r"(?<![\w.])print\(", line) and "the command's result" not in line:
                prints.append(f"{path.relative_to(SRC)}:{i}: {line.strip()}")
    assert prints == []
