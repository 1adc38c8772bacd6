"""The first screen of the report: the answer to "how hard do ordinary drivers brake here?"
in a few sentences a reviewer reads at a glance.

Everything comes from ``summary.json`` (:func:`lib.stats.summarise`): the number of stops,
the mean with its 95 % interval (with the calibration's shared error when the events state
it, :func:`lib.stats.deconvolve` eq. 3), the drivers' spread with the measurement noise
taken out (eq. 1) beside the observed one, the 15th / 50th / 85th percentiles, the 95/95
tolerance interval and one verdict per expert threshold in words
(:func:`lib.stats.verdicts`). Numbers are rounded to what the measurement supports (two
decimals, m/s^2); a figure that could not be computed is said in words, never ``NaN``.
"""
from __future__ import annotations

from typing import Any, Mapping

from .report import number as _num
from .stats import verdicts


def _iv(iv: Any, nd: int = 2) -> str:
    if not isinstance(iv, Mapping):
        return "not computed"
    return f"{_num(iv.get('low'), nd)}–{_num(iv.get('high'), nd)}"


def headline_markdown(summary: Mapping, quantity: str | None = None) -> str:
    """Markdown of the report's first screen.

    Parameters
    ----------
    summary : mapping
        ``summary.json`` as loaded.
    quantity : str, optional
        The quantity to state (default: the first of ``summary["quantities"]``, the
        schema's headline quantity ``mean_decel_ms2``).

    Returns
    -------
    str
        A bold answer line, a bullet list (spread, percentiles, tolerance interval) and one
        bullet per threshold verdict; for fewer than two events a sentence saying why there
        is no distribution.
    """
    qs = summary.get("quantities") or {}
    if not qs:
        return "**No statistics**: the summary holds no quantity."
    q = quantity or next(iter(qs))
    d = qs[q]
    n = int(d.get("n") or 0)
    label = d.get("label", q)
    if n < 2:
        return (f"**{n} braking-to-stop event{'s' if n != 1 else ''}**: too few for a "
                "distribution; section 4 lists the rejected candidates and their reasons.")
    cor = d.get("corrected") if isinstance(d.get("corrected"), Mapping) else None
    ci = (cor or {}).get("mean_ci_with_calibration") or d.get("bootstrap_ci_mean")
    ci_what = ("sampling, calibration and build-up error"
               if cor and cor.get("mean_ci_with_calibration") else "bootstrap")
    out = [f"**{n} stops: {label} {_num(d.get('mean'))} m/s² "
           f"(95 % CI {_iv(ci)}, {ci_what}).**", ""]
    if cor:
        out.append(f"- Spread between drivers: sd **{_num(cor['sd'])} m/s²** after removing "
                   f"the measurement noise (95 % CI {_iv(cor.get('sd_ci'))}; observed sd "
                   f"{_num(d.get('sd'))}, measurement noise sd {_num(cor.get('noise_sd'))}).")
        pc, what = cor.get("percentiles") or {}, "noise-corrected"
        ti = cor.get("tolerance_interval")
    else:
        why = d.get("corrected") if isinstance(d.get("corrected"), str) else "not computed"
        out.append(f"- Spread between drivers: observed sd **{_num(d.get('sd'))} m/s²** "
                   f"(measurement noise not removed: {why}).")
        pc, what = d.get("percentiles") or {}, "observed"
        ti = d.get("tolerance_interval")
    out.append(f"- 15th / 50th / 85th percentile ({what}): {_num(pc.get('p15'))} / "
               f"{_num(pc.get('p50'))} / {_num(pc.get('p85'))} m/s².")
    if isinstance(ti, Mapping):
        out.append(f"- At least {100 * ti['coverage']:.0f} % of drivers brake "
                   f"between {_num(ti.get('low'))} and {_num(ti.get('high'))} m/s² "
                   f"(normal tolerance interval, "
                   f"{100 * ti['confidence']:.0f} % confidence, {what}).")
    out.append("")
    out.append("**Against the figures practice quotes:**")
    out.append("")
    out += [f"- {v}" for v in verdicts(summary, q)]
    return "\n".join(out)
