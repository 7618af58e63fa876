"""The comparison of ComPose with the systems of its Fig. 2 and Tab. 4 (`bin/compare`).

  runner  `run_comparison(out_dir, base, steps=, batch_size=, ...)`: AG-Pose, the oracle AG-Pose
          (complete input), the two-stage pipeline trained separately and jointly, and ComPose,
          each trained by `train.train_and_evaluate` at one budget, evaluated and timed alike
  report  `write_report(rows, out_dir)`: compare.md (Fig. 2 and Tab. 4 tables, the claims
          checked on the rows) and the Fig. 2-style PNG; `check_claims(rows)`

docs/compare.md describes the systems, the budget and how to resume.
"""

from compose_jax.compare.report import SYSTEMS, Claim, check_claims, write_report
from compose_jax.compare.runner import run_comparison, system_stages, with_budget

__all__ = [
    "SYSTEMS",
    "Claim",
    "check_claims",
    "run_comparison",
    "system_stages",
    "with_budget",
    "write_report",
]
