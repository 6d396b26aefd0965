"""What happened in a run, for a person: a static HTML report built from the
evidence store alone (``run_report``), an MP4 / WebM video per episode
(``video``), and the body as a page with PNGs (``body_report``).

- ``write_report(run_dir) -> Path`` (``knowbody report RUN_DIR``): index,
  one page per episode, videos, the published body; a store that fails
  verification gets a warning banner.
- ``write_body_report(store, body_id=None) -> Path`` (``knowbody body show``).
"""

from knowbody_jax.report.body_report import write_body_report
from knowbody_jax.report.run_report import ReportError, write_report

__all__ = ["write_report", "write_body_report", "ReportError"]
