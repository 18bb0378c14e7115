"""The documented messages are the code's: docs/errors.md's argument table against what the constructors raise."""

import re
from pathlib import Path

import pytest

from sb3_fasttd3 import FastSAC, FastTD3

ERRORS = Path(__file__).resolve().parent.parent / "docs" / "errors.md"
ROW = re.compile(r"^\| (FastTD3|FastSAC) \| `(.+)` \| (.+) \|$")
ROWS = [ROW.match(line).groups() for line in ERRORS.read_text().splitlines() if ROW.match(line)]


def test_the_argument_table_is_there():
    assert len(ROWS) > 40


@pytest.mark.parametrize("algorithm, arguments, message", ROWS, ids=[row[1] for row in ROWS])
def test_each_documented_argument_refusal_is_what_the_code_says(algorithm, arguments, message):
    algorithm_class = {"FastTD3": FastTD3, "FastSAC": FastSAC}[algorithm]
    kwargs = eval(f"dict({arguments})")  # the documented call
    kwargs.setdefault("policy", "MlpPolicy")
    with pytest.raises(ValueError) as caught:
        algorithm_class(env="NoSuchEnv-v0", **kwargs)
    assert str(caught.value) == f"Invalid {algorithm} arguments: {message.replace(chr(92) + '|', '|')}"
