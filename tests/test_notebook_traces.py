"""Executes experiments/notebooks/frequency_traces.ipynb end to end (nbclient) on the session's tiny checkpoint."""

from __future__ import annotations

import os
import pathlib

import nbformat
from nbclient import NotebookClient

NB = pathlib.Path(__file__).resolve().parent.parent / "experiments" / "notebooks" / "frequency_traces.ipynb"


def test_frequency_traces_notebook(tiny_favla_checkpoint, tmp_path, monkeypatch):
    out = tmp_path / "trace.png"
    monkeypatch.setenv("FAVLA_CHECKPOINT", str(tiny_favla_checkpoint["checkpoint"]))
    monkeypatch.setenv("FAVLA_MAX_STEPS", "16")
    monkeypatch.setenv("FAVLA_OUT", str(out))
    monkeypatch.setenv("FAVLA_REPO", str(NB.parent.parent.parent))
    nb = nbformat.read(NB, as_version=4)
    NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}).execute()
    text = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []))
    assert "wrote" in text and "favla_tiny on gear" in text
    assert out.stat().st_size > 10_000
    assert any("image/png" in o.get("data", {}) for c in nb.cells for o in c.get("outputs", []))
    assert os.environ["FAVLA_MAX_STEPS"] == "16"
