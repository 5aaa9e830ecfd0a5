"""The safety report (`sightlink-gs safety --report DIR`): one row and one set of heatmaps per
distinct plan, what every variant changes, and obstacles that do not look like risk 1."""

from __future__ import annotations

import base64
import io
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("rep")
    run = subprocess.run([sys.executable, "-m", "groundstation.cli", "safety", "depot", "--variants", "--json",
                          "--report", str(out)], cwd=REPO, capture_output=True, text=True, timeout=600, check=True)
    return json.loads(run.stdout), (out / "report.html").read_text()


@pytest.mark.slow
def test_identical_plans_share_a_row_and_their_heatmaps(report):
    data, page = report
    groups: dict[tuple, list[str]] = {}
    for p in data["plans"]:  # the reference: same variant, same queues as sets of activities
        groups.setdefault((p["variant"], tuple(frozenset(q) for q in p["queues"])), []).append(p["plan"])
    table = page.split("<h2>Plans")[1].split("</table>")[0]
    rows = re.findall(r"<tr[^>]*><td>(.*?)</td>", table)
    assert len(rows) == len(groups) < len(data["plans"])
    for names in groups.values():
        label = names[0] + (f" <small>(= {', '.join(names[1:])})</small>" if names[1:] else "")
        assert label in rows
    titles = re.findall(r"<h3>(.*?)</h3>", page)
    assert len(titles) == len(set(titles))
    assert all(t.split(" = ")[0] in {n[0] for n in groups.values()} for t in titles)


@pytest.mark.slow
def test_every_variant_says_what_it_changes(report):
    data, page = report
    section = page.split("<h2>Variants")[1].split("</table>")[0]
    assert set(re.findall(r"<tr><td>(\w+)</td>", section)) == set(data["variants"])
    assert "equipment count times 2" in section and "speed times 1.5" in section and "moved" in section
    assert data["variant_changes"]["resources"] == "every activity's equipment count times 2"


@pytest.mark.slow
def test_obstacles_are_grey_not_the_colour_of_risk_one(report):
    import matplotlib.pyplot as plt

    _, page = report
    maps = page.split("<h2>Heatmaps")[1]
    png = re.search(r'src="data:image/png;base64,([^"]+)"', maps).group(1)
    img = plt.imread(io.BytesIO(base64.b64decode(png)))[..., :3]
    grey = np.all(np.abs(img - np.array([0x9E, 0x9E, 0x9E]) / 255) < 0.02, axis=-1).sum()
    worst = np.all(np.abs(img - np.array(plt.get_cmap("RdYlGn_r")(1.0)[:3])) < 0.02, axis=-1).sum()
    # the depot's buildings and the outside of its site cover far more of the picture than the
    # colour bar's top, the only place risk 1 may show
    assert grey > 2000 and worst < grey / 10, (grey, worst)
