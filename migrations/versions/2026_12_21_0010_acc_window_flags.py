"""``acc_calibrations.flag``: a fitted ACC window that is not to be trusted, with the reason in words.

A window is refused (not fitted) or fitted; a fitted window is flagged when its law is not physical (T ≤ 0,
s0 < 0), unstable (a pole of the step-Δt law on or outside the unit circle), oscillating (damping ratio
ζ < 0.3), not identified (the fit's own posterior: the time-gap prior outweighs the data, or no convergence) or
implausible (T outside [0.3, 4] s, s0 above 20 m); see ``app/engine/car_following/law.py`` and
``learning.py``. Flagged windows stay stored, and are left out of the driver's summary and the eco library.

Backfill: the rules that need only β are applied here to the stored β of the fitted rows (a frozen copy in
plain Python, no app import: a migration must keep meaning what it meant when it was written), at the
scoring step Δt = 0.1 s every stored calibration was fitted at (``ScoreConfig.dt_s``). The identification
rule needs the fit's Jacobian, which is not stored: re-score a trip to get it. Downgrade drops the column.

Revision ID: 0010
Revises: 0009
Create Date: 2026-12-21
"""

import cmath
import math
from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0010"
down_revision: str | None = "0009"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_DT_S = 0.1
_ZETA_OSCILLATING = 0.3
_TIME_GAP_S = (0.3, 4.0)
_STANDSTILL_MAX_M = 20.0


def _flag(beta: list[float]) -> str | None:
    """The β-only rules of ``law.law_flag`` and ``learning._trust_flag`` as of this revision."""
    b0, b1, b2, b3 = (float(b) for b in beta)
    if b3 == 0.0:
        return "not physical: implied time gap nan s ≤ 0"
    time_gap, standstill = -(b1 + b2) / b3, -b0 / b3
    k = -2.0 / _DT_S**2
    c, k_s = -(k * b2 - 2.0 / _DT_S), k * b3  # k_v + k_s·T = −γ2 [1/s], k_s = γ3 [1/s²]
    if not time_gap > 0.0:
        return f"not physical: implied time gap {time_gap:.2f} s ≤ 0"
    if not standstill >= 0.0:
        return f"not physical: implied stand-still gap {standstill:.2f} m < 0"
    trace = 2.0 - c * _DT_S - 0.5 * k_s * _DT_S**2
    det = 1.0 - c * _DT_S + 0.5 * k_s * _DT_S**2
    root = cmath.sqrt(trace * trace - 4.0 * det)
    radius = max(abs((trace + root) / 2.0), abs((trace - root) / 2.0))
    if not radius < 1.0:
        return (
            f"unstable law: a pole of the step-{_DT_S:g} s law at |z| = {radius:.3f} ≥ 1 "
            f"(k_s = {k_s:.3f} 1/s², k_v + k_s·T = {c:.3f} 1/s)"
        )
    zeta = c / (2.0 * math.sqrt(k_s))
    if zeta < _ZETA_OSCILLATING:
        return f"oscillating law: damping ratio {zeta:.2f} < {_ZETA_OSCILLATING:g}"
    if not (_TIME_GAP_S[0] <= time_gap <= _TIME_GAP_S[1]):
        return f"implausible: implied time gap {time_gap:.2f} s outside [{_TIME_GAP_S[0]:g}, {_TIME_GAP_S[1]:g}] s"
    if not standstill <= _STANDSTILL_MAX_M:
        return f"implausible: implied stand-still gap {standstill:.2f} m outside [0, {_STANDSTILL_MAX_M:g}] m"
    return None


def upgrade() -> None:
    op.add_column("acc_calibrations", sa.Column("flag", sa.Text(), nullable=True))
    table = sa.table(
        "acc_calibrations",
        sa.column("id", sa.Integer),
        sa.column("beta", sa.JSON),
        sa.column("refused", sa.Text),
        sa.column("flag", sa.Text),
    )
    conn = op.get_bind()
    rows = conn.execute(
        sa.select(table.c.id, table.c.beta).where(table.c.refused.is_(None), table.c.beta.is_not(None))
    ).all()
    for row_id, beta in rows:
        if not (isinstance(beta, list) and len(beta) == 4 and all(isinstance(b, int | float) for b in beta)):
            continue
        flag = _flag(beta)
        if flag is not None:
            conn.execute(sa.update(table).where(table.c.id == row_id).values(flag=flag))


def downgrade() -> None:
    with op.batch_alter_table("acc_calibrations") as batch:
        batch.drop_column("flag")
