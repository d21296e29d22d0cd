"""A test sequence's report: JSON, JUnit XML (the format CI servers and test managers read), a picture a segment."""
from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

from hil.control.sequence import CRITERIA

__all__ = ["junit_xml", "write_pictures"]


def _failure_text(seg: dict[str, Any]) -> str:
    """The criteria a segment failed, for a person: figure, measured, the limit and its sense."""
    return "; ".join(f"{v['figure']} {_num(v['measured'])}, expected "
                     f"{'at most' if CRITERIA[v['criterion']][1] == 'max' else 'at least'} {v['limit']:g}"
                     for v in seg["criteria"] if not v["passed"])


def _num(value: float | None) -> str:
    return "not reached" if value is None else f"{value:.4g}"


def junit_xml(result: dict[str, Any]) -> str:
    """One testsuite, a testcase per segment with criteria (a failure element for each that failed)."""
    cases = [s for s in result["segments"] if s["criteria"]]
    suite = ET.Element("testsuite", name=result["sequence_name"], tests=str(len(cases)),
                       failures=str(sum(not s["passed"] for s in cases)), errors="0",
                       time=f"{result['duration_s']:.3f}")
    props = ET.SubElement(suite, "properties")
    for key in ("controller", "gains", "case", "config"):
        ET.SubElement(props, "property", name=key, value=str(result[key]))
    for seg in cases:
        case = ET.SubElement(suite, "testcase", classname=f"hil.test.{result['sequence_name']}", name=seg["name"],
                             time=f"{seg['t_end_s'] - seg['t_start_s']:.3f}")
        if not seg["passed"]:
            failure = ET.SubElement(case, "failure", message=_failure_text(seg))
            failure.text = "\n".join(f"{v['criterion']}: measured {_num(v['measured'])}, limit {v['limit']:g}"
                                     for v in seg["criteria"])
        out = ET.SubElement(case, "system-out")
        out.text = "\n".join(f"{v['figure']}: {_num(v['measured'])} (limit {v['limit']:g})" for v in seg["criteria"])
    root = ET.Element("testsuites")
    root.append(suite)
    ET.indent(root)
    return ET.tostring(root, encoding="unicode", xml_declaration=True) + "\n"


def write_pictures(result: dict[str, Any], t_s: list[float], x_m: list[float], xd_m: list[float],
                   out_dir: Path) -> list[Path]:
    """A PNG a segment: x_d and x in mm above, the error below, the verdict in the title."""
    import bisect

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    for seg in result["segments"]:
        lo, hi = bisect.bisect_left(t_s, seg["t_start_s"]), bisect.bisect_left(t_s, seg["t_end_s"])
        if hi - lo < 2:
            continue
        t = t_s[lo:hi]
        fig, (top, bottom) = plt.subplots(2, 1, sharex=True, figsize=(8, 5), constrained_layout=True)
        top.plot(t, [v * 1e3 for v in xd_m[lo:hi]], label="x_d", color="0.4", linestyle="--")
        top.plot(t, [v * 1e3 for v in x_m[lo:hi]], label="x", color="C0")
        bottom.plot(t, [(a - b) * 1e3 for a, b in zip(x_m[lo:hi], xd_m[lo:hi])], color="C3")
        top.set_ylabel("position [mm]")
        bottom.set_ylabel("e = x - x_d [mm]")
        bottom.set_xlabel("time in the sequence [s]")
        top.legend(fontsize=8)
        verdict = "" if not seg["criteria"] else ("  PASSED" if seg["passed"] else "  FAILED: " + _failure_text(seg))
        top.set_title(f"{seg['name']}{verdict}", fontsize=9)
        for a in (top, bottom):
            a.grid(True, alpha=0.3)
        path = out_dir / f"segment_{seg['index'] + 1:02d}_{seg['kind']}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        paths.append(path)
    return paths
