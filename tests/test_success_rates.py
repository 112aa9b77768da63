"""The README's success rates on seeded random problems (slow: ``make test-all``)."""

import pytest

from chddp_opt.bench import RANDOM_SEEDS, random_problems

# solved / tried, as stated in the README ("Random problems")
README_RATES = {"box_pushing": 16, "hybrid_integrator": 10, "dubins_gears": 10}


@pytest.mark.slow
@pytest.mark.parametrize("system", sorted(README_RATES))
def test_random_problem_success_rate_matches_readme(system):
    rows = random_problems([system])
    assert len(rows) == len(RANDOM_SEEDS[system])
    solved = sum(r["success"] for r in rows)
    assert solved >= README_RATES[system], [(r["seed"], r["success"]) for r in rows]
