"""Reproduction of every example and figure of Guyon & Males (2017), §4–§6, the
off-axis prediction of §2.5 and §7.1, and §7.2's hybrid of EOF and a frozen-flow model.

``aopredict paper --out DIR [--quick]`` runs :func:`run`: PNG figures, ``results.json`` and
``results.md`` (each measured figure beside the paper's). See docs/paper.md.
"""
from __future__ import annotations

import time
from pathlib import Path

from tqdm import tqdm

from . import report


def run(out_dir, quick: bool = False) -> dict:
    """Run every case; return ``results.json``'s content."""
    from . import hci, hybrid, offaxis, tiptilt, wavefront

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    results: list[report.Result] = []
    steps = tqdm(total=5, desc="paper", unit="case")
    steps.set_postfix_str("§4 tip-tilt")
    results += tiptilt.run(out, quick=quick)[0]
    steps.update()
    steps.set_postfix_str("§5 full wavefront")
    wf_results, sim = wavefront.run(out, quick=quick)
    results += wf_results
    steps.update()
    steps.set_postfix_str("§6 high-contrast imaging")
    skip = 2 * sim["filter"].order
    results += hci.run(sim["integrator"][skip:], sim["predictive"][skip:], sim["pupil"], out,
                       quick=quick)[0]
    steps.update()
    steps.set_postfix_str("§2.5/§7.1 off-axis direction")
    case = wavefront.WavefrontCase.quick() if quick else wavefront.WavefrontCase()
    results += offaxis.run(case, out, quick=quick)
    steps.update()
    steps.set_postfix_str("§7.2 hybrid EOF")
    results += hybrid.run(case, out, quick=quick)
    steps.update()
    steps.close()
    runtime = time.perf_counter() - t0
    report.write(results, out, runtime, quick)
    return {r.key: r.value for r in results} | {"runtime_s": runtime}
