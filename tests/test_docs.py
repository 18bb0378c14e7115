"""The documented messages are the code's: docs/errors.md's argument table against what the constructors raise."""

import inspect
import re
from pathlib import Path

import pytest

from sb3_fasttd3 import FastSAC, FastTD3
from sb3_fasttd3.common.utils import LEARNING_RATE_KWARGS

ERRORS = Path(__file__).resolve().parent.parent / "docs" / "errors.md"
ROW = re.compile(r"^\| (FastTD3|FastSAC) \| `(.+)` \| (.+) \|$")
ROWS = [ROW.match(line).groups() for line in ERRORS.read_text().splitlines() if ROW.match(line)]
ALGORITHMS = {"FastTD3": FastTD3, "FastSAC": FastSAC}


class Invalid:
    """A value no argument accepts."""

    def __repr__(self) -> str:
        return "Invalid()"


#: Values to find out whether an argument is checked: one of them is refused by every check of an argument
PROBES = (Invalid(), {"?": Invalid()}, -(10**9))


def refusals(algorithm, **kwargs) -> list[str]:
    """:return: The problems the constructor reports for ``kwargs`` (none if it goes on to make the env)."""
    prefix = f"Invalid {algorithm.__name__} arguments: "
    try:
        algorithm(**{"policy": "MlpPolicy", **kwargs}, env="NoSuchEnv-v0")
    except ValueError as error:
        if str(error).startswith(prefix):
            return str(error)[len(prefix) :].split("; ")
    except Exception:  # (an argument that fails otherwise is not checked: nothing to document)
        pass
    return []


def names(problem: str) -> str:
    """:return: The argument a problem names: ``policy_kwargs['net_arch']``, ``tau``, ``replay_buffer_kwargs``..."""
    return re.match(r"(policy_kwargs\['\w+'\]|\w+)", problem).group(1)


def checked_arguments(algorithm) -> set[str]:
    """:return: The arguments, and the keys of ``policy_kwargs``, that ``algorithm``'s constructor checks."""
    checked = set()
    for name in inspect.signature(algorithm.__init__).parameters:
        checked |= {names(problem) for value in PROBES for problem in refusals(algorithm, **{name: value})} & {name}
    keys = set(LEARNING_RATE_KWARGS)  # the policy_kwargs keys the policies take (and the learning rates')
    for policy in algorithm.policy_aliases.values():
        for cls in policy.__mro__:
            if "__init__" in vars(cls):
                keys |= set(inspect.signature(cls.__init__).parameters)
    for key in keys:
        name = f"policy_kwargs['{key}']"
        checked |= {names(problem) for value in PROBES for problem in refusals(algorithm, policy_kwargs={key: value})} & {name}
    return checked


def documented_arguments() -> set[str]:
    """:return: The arguments, and keys of ``policy_kwargs``, of the table's calls (of either algorithm)."""
    documented = set()
    for _, arguments, _ in ROWS:
        for name, value in eval(f"dict({arguments})").items():
            documented.add(name)
            if name == "policy_kwargs" and isinstance(value, dict):
                documented |= {f"policy_kwargs['{key}']" for key in value}
    return documented


@pytest.mark.parametrize("algorithm", [FastTD3, FastSAC], ids=["FastTD3", "FastSAC"])
def test_every_argument_the_constructor_checks_has_a_row(algorithm):
    checked = checked_arguments(algorithm)
    # (the probes find the checks: at least the ones that every algorithm of SB3 has)
    assert {"learning_rate", "batch_size", "tau", "gamma", "policy_kwargs['net_arch']"} <= checked
    missing = sorted(checked - documented_arguments())
    assert not missing, f"docs/errors.md has no row for the checked arguments {missing}"


@pytest.mark.parametrize("algorithm, arguments, message", ROWS, ids=[row[1] for row in ROWS])
def test_each_documented_argument_refusal_is_what_the_code_says(algorithm, arguments, message):
    algorithm_class = ALGORITHMS[algorithm]
    kwargs = eval(f"dict({arguments})")  # the documented call
    kwargs.setdefault("policy", "MlpPolicy")
    with pytest.raises(ValueError) as caught:
        algorithm_class(env="NoSuchEnv-v0", **kwargs)
    assert str(caught.value) == f"Invalid {algorithm} arguments: {message.replace(chr(92) + '|', '|')}"
