"""examples/walk.ipynb runs under nbclient in a kernel of this interpreter: the figure is a PNG
output, the replay an inline iframe, the notebook's matplotlib backend untouched; and the figure
functions leave a script's backend and pyplot alone too."""

from __future__ import annotations

import base64
import json
import sys
from pathlib import Path

import pytest

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "walk.ipynb"


def _kernel_here(root: Path) -> str:
    """A kernelspec that starts ipykernel on this very interpreter (not whatever ``python3`` is)."""
    d = root / "kernels" / "wbc-dcm-test"
    d.mkdir(parents=True)
    (d / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "wbc-dcm test", "language": "python"}))
    return "wbc-dcm-test"


def test_walk_notebook_runs(tmp_path, monkeypatch):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    pytest.importorskip("ipykernel")
    monkeypatch.setenv("JUPYTER_PATH", str(tmp_path / "jupyter"))
    monkeypatch.delenv("MPLBACKEND", raising=False)  # the kernel's own default (inline), not the tests' Agg
    name = _kernel_here(tmp_path / "jupyter")
    nb = nbformat.read(EXAMPLE, as_version=4)
    nb.cells.append(nbformat.v4.new_code_cell(  # the tests' own last cell: tqdm's widget form in a kernel
        "from wbc_dcm import progress\nbar = progress.Progress(1.0)\nbar.update(0.5)\nbar.close()\nprogress.in_notebook()"))
    client = nbclient.NotebookClient(nb, timeout=300, kernel_name=name, resources={"metadata": {"path": str(tmp_path)}})
    try:
        client.km = client.create_kernel_manager()
        client.start_new_kernel()
        client.start_new_kernel_client()
    except Exception as e:  # noqa: BLE001  (no kernel on this machine: nothing to test here)
        if client.km is not None and client.km.has_kernel:
            client.km.shutdown_kernel(now=True)
        pytest.skip(f"a Jupyter kernel cannot start here: {type(e).__name__}: {e}")
    client.execute()  # raises CellExecutionError with the cell's traceback if a cell fails

    outs = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "execute_result"]
    summary, figure, replay, backend, notebook = (o["data"] for o in outs)
    assert notebook["text/plain"] == "True"
    widgets = [o for o in nb.cells[-1].outputs if "application/vnd.jupyter.widget-view+json" in o.get("data", {})]
    assert widgets, nb.cells[-1].outputs  # the bar is a widget, not hidden
    assert "'fell': False" in summary["text/plain"]
    png = base64.b64decode(figure["image/png"])
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 50_000  # a drawn 16 x 11 in figure, not a blank
    html = replay["text/html"]
    assert html.startswith("<iframe srcdoc=") and "MeshCat.Viewer" in html and "set_animation" in html
    assert "inline" in backend["text/plain"]


def test_figures_leave_the_backend_and_pyplot_alone(tmp_path):
    import matplotlib

    from wbc_dcm.plots import plot_run, run_figure
    from wbc_dcm.robot import load_robot
    from wbc_dcm.viz.replay import fake_log

    before = matplotlib.get_backend()
    log = fake_log(load_robot("biped12"), duration=1.0)
    log["footsteps_nominal"] = log["footsteps_planned"]
    summary = {"scenario": "fake", "robot": "biped12", "steps": 2, "distance": 0.25, "max_dcm_error": 0.03}
    fig = run_figure(log, summary)
    assert len(fig.axes) == 7 and callable(fig._repr_png_)  # (its PNG: the notebook test)
    assert plot_run(tmp_path / "p.png", log, summary).get_size_inches().tolist() == [16.0, 11.0]
    assert (tmp_path / "p.png").stat().st_size > 50_000
    assert matplotlib.get_backend() == before
    if "matplotlib.pyplot" in sys.modules:
        assert sys.modules["matplotlib.pyplot"].get_fignums() == []


def test_viewer_shows_in_a_cell_live_or_recorded(biped):
    """A live viewer's cell is an iframe of its server's page (which answers); a viewer without a
    server, its own page inline; a closed live viewer says so."""
    import urllib.request

    from wbc_dcm.viz.viewer import Viewer

    v = Viewer(biped)
    try:
        html = v._repr_html_()
        assert html.startswith(f'<iframe src="{v.url}"')
        with urllib.request.urlopen(v.url, timeout=10) as r:
            assert r.status == 200
    finally:
        v.close()
    assert "closed" in v._repr_html_()
    with Viewer(biped, open_server=False) as v:
        html = v._repr_html_()
    assert html.startswith("<iframe srcdoc=") and "MeshCat.Viewer" in html


def test_progress_follows_simulated_time_and_hides_when_nobody_sees_it(monkeypatch, capsys):
    from wbc_dcm import progress

    bar = progress.Progress(2.0, enabled=True)
    assert not bar.enabled  # pytest's stderr is no terminal, and this is no notebook
    bar.update(1.0)
    bar.close()
    monkeypatch.setattr(progress, "visible", lambda enabled=True: enabled)
    bar = progress.Progress(2.0, enabled=True)
    for i in range(401):  # the loop's 200 Hz ticks over 2 s
        bar.update(i * 0.005, f"steps {i // 160}")
    bar.close()
    err = capsys.readouterr().err
    assert "2.00/2.00 s" in err and "steps 2" in err
    assert not progress.Progress(2.0, enabled=False).enabled
