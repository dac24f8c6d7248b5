"""The notebooks run: executed at a small size (NLOSJAX_NB_SMALL=1) with nbclient.

The committed notebooks carry no outputs (stripped), so a notebook that breaks shows here and
not as a stale picture.
"""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NB_DIR = Path(__file__).resolve().parents[1] / "notebooks"
NOTEBOOKS = sorted(NB_DIR.glob("*.ipynb"))


def test_there_are_notebooks():
    names = [p.stem for p in NOTEBOOKS]
    assert names == ["01_quickstart", "02_gram_kernel", "03_priors_and_tuning",
                     "04_real_data"]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_is_stripped(path):
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    for cell in nb.cells:
        if cell.cell_type == "code":
            assert cell.outputs == [], f"{path.name}: a cell has outputs; strip them"
            assert cell.execution_count is None, f"{path.name}: execution_count is set"


async def _execute(path, slots):
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=300, kernel_name="python3",
                                     resources={"metadata": {"path": str(NB_DIR)}})
    async with slots:
        t0 = time.perf_counter()
        try:  # raises CellExecutionError with the cell and traceback on an error
            await client.async_execute()
        except Exception as exc:  # reported by the notebook's own test
            return nb, time.perf_counter() - t0, exc
        return nb, time.perf_counter() - t0, None


_RESULTS: dict = {}


def _run(path):
    """Execute one notebook at the small size (once per session)."""
    if path.stem not in _RESULTS:
        with pytest.MonkeyPatch.context() as mp:
            mp.setenv("NLOSJAX_NB_SMALL", "1")
            mp.setenv("NLOSJAX_PROGRESS", "0")
            mp.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
            _RESULTS[path.stem] = asyncio.run(_execute(path, asyncio.Semaphore(1)))
    return _RESULTS[path.stem]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_code_compiles(path):
    """Every code cell is valid Python (IPython magics aside): the cheap check of the notebooks
    that are executed only with ``-m slow``."""
    nb = nbformat.read(path, as_version=4)
    for i, cell in enumerate(nb.cells):
        if cell.cell_type == "code":
            src = "\n".join(line for line in cell.source.splitlines()
                            if not line.lstrip().startswith(("%", "!")))
            compile(src, f"{path.name}[cell {i}]", "exec")


# executing a notebook costs 30-60 s on 2 cores: they run with -m slow; the default suite
# checks that they are stripped and that their code compiles
@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_executes(path):
    nb, elapsed, error = _run(path)
    if error is not None:
        raise error
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    images = [o for o in outputs if o.output_type == "display_data" and "image/png" in o.data]
    assert images, f"{path.name}: drew no figure"
    text = "".join(o.get("text", "") for o in outputs if o.output_type == "stream")
    assert "notebook ran in" in text
    # at the small size every notebook is quick; a slow one means the size switch broke
    assert elapsed < 200, f"{path.name} took {elapsed:.0f} s at the small size"
    print(f"{path.name}: {elapsed:.1f} s")
