"""Every reader against mutated real files (``tests/fuzz_cases.py``): a short seeded run; the
benchmark (``benchmarks/fuzz.py``) runs 10,000 cases per reader. A mutated file is read or refused
with the project's input error — never another exception — and no case takes over 2 s."""

import pytest
from hypothesis import HealthCheck, given, settings

from tests.fuzz_cases import TARGETS, mutated, mutations

EXAMPLES = 100


@pytest.mark.parametrize("name", sorted(TARGETS))
def test_a_reader_reads_or_refuses_every_mutated_real_file(name, tmp_path):
    target = TARGETS[name]
    target.run(target.seed, tmp_path / "warm-up")         # imports outside the 2 s deadline
    outcomes: list[str] = []

    @settings(max_examples=EXAMPLES, deadline=2000, derandomize=True, database=None,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
    @given(mutations(len(target.seed)))
    def case(edits: tuple) -> None:
        outcomes.append(target.run(mutated(target.seed, edits), tmp_path / "case"))

    case()
    assert len(outcomes) >= EXAMPLES and set(outcomes) <= {"read", "refused"}
    assert "refused" in outcomes                   # the mutations do reach the reader's checks
