"""Results of the paper reproduction: each measured figure beside the paper's."""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path


@dataclass
class Result:
    """One measured figure.

    Attributes
    ----------
    key : str
        Key in ``results.json`` (for example ``"tiptilt_low_noise_residual_mas"``).
    description : str
        What was measured, in a few words.
    value : float
        Our measurement.
    paper : str
        The paper's figure, as the paper states it (for example ``"0.02"`` or ``"≈ 100×"``).
    unit : str
        Unit of ``value`` ("mas", "nm", "×", "s", or "" for a ratio).
    section : str
        Paper section (for example ``"§4.3"``).
    """

    key: str
    description: str
    value: float
    paper: str
    unit: str
    section: str


def write(results: list[Result], out: Path, runtime_s: float, quick: bool) -> None:
    """Write ``results.json`` (key → number) and ``results.md`` (a table beside the paper)."""
    out = Path(out)
    data = {r.key: float(r.value) for r in results}
    data["runtime_s"] = float(runtime_s)
    (out / "results.json").write_text(json.dumps(data, indent=1) + "\n")
    (out / "results_detail.json").write_text(
        json.dumps([asdict(r) for r in results], indent=1, default=float) + "\n")
    lines = [
        "# Reproduction of Guyon & Males (2017)",
        "",
        f"{'Quick run (shortened sequences)' if quick else 'Full run'}; "
        f"total runtime {runtime_s:.0f} s.",
        "",
        "| section | figure | ours | paper | unit | key |",
        "|---|---|---|---|---|---|",
    ]
    for r in results:
        lines.append(f"| {r.section} | {r.description} | {r.value:.4g} | {r.paper} | {r.unit} "
                     f"| `{r.key}` |")
    (out / "results.md").write_text("\n".join(lines) + "\n")
