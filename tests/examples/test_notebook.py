"""examples/notebooks/exploration_bonus.ipynb: stored executed with its figures; it runs, or stops clearly."""

import json
from pathlib import Path

import nbformat
import pytest
import torch
from nbclient import NotebookClient
from nbclient.exceptions import CellExecutionError

NOTEBOOK = Path(__file__).resolve().parents[2] / "examples" / "notebooks" / "exploration_bonus.ipynb"
MACHINE_PATHS = ("/tmp/", "/home/", "/root/", "/work/", "/Users/")


def _outputs(nb):
    return [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]


def _text(nb):
    return "".join(o.get("text", "") for o in _outputs(nb))


def _execute(run_dir, monkeypatch):
    monkeypatch.setenv("EXPLOREVLA_RUN", str(run_dir))
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    nb = nbformat.read(NOTEBOOK, as_version=4)
    NotebookClient(nb, timeout=300, kernel_name="python3",
                   resources={"metadata": {"path": str(NOTEBOOK.parent)}}).execute()
    return nb


def test_notebook_is_stored_executed_with_its_figures_and_no_machine_paths():
    nb = nbformat.read(NOTEBOOK, as_version=4)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code and all(c.execution_count is not None for c in code)
    outputs = _outputs(nb)
    assert not [o for o in outputs if o.output_type == "error" or o.get("name") == "stderr"]
    images = [o for o in outputs if "image/png" in o.get("data", {})]
    assert len(images) >= 2  # the bonus scatter and the before / after pictures
    assert "correlation between L2 and bonus" in _text(nb) and "saved runs/grpo_navsim/plots/" in _text(nb)
    stored = json.dumps([o for o in outputs if o.output_type == "stream"])
    assert not [p for p in MACHINE_PATHS if p in stored]


def test_notebook_stops_with_a_clear_error_without_a_run(tmp_path, monkeypatch):
    first = next(c for c in nbformat.read(NOTEBOOK, as_version=4).cells if c.cell_type == "code")
    monkeypatch.setenv("EXPLOREVLA_RUN", str(tmp_path / "no_run"))
    with pytest.raises(FileNotFoundError, match=r"no finished run of the main job .* set EXPLOREVLA_RUN"):
        exec(compile(first.source, "first cell", "exec"), {})  # the cell that finds the run, in-process
    monkeypatch.delenv("EXPLOREVLA_RUN")
    monkeypatch.chdir(tmp_path)  # nothing above; the package's checkout may hold a run: then it is found
    namespace = {}
    try:
        exec(compile(first.source, "first cell", "exec"), namespace)
    except FileNotFoundError as err:
        assert "runs/grpo_navsim" in str(err) and "python examples/grpo_navsim.py" in str(err)
    else:
        assert namespace["finished"](namespace["RUN"])


@pytest.mark.slow
def test_notebook_stops_with_a_clear_error_in_its_kernel_too(tmp_path, monkeypatch):
    with pytest.raises(CellExecutionError, match="no finished run of the main job"):
        _execute(tmp_path / "no_run", monkeypatch)


@pytest.fixture
def small_run(tmp_path):
    """A run directory as the main job leaves it after stage 1: scenes, a complete calibrated stage 1."""
    from explorevla_rl.scenes.synthetic import generate_dataset
    from explorevla_rl.world_model.checkpoint import save_checkpoint
    from explorevla_rl.world_model.config import ModelConfig, TokenizerConfig
    from explorevla_rl.world_model.model import UnifiedModel
    from explorevla_rl.world_model.normalizer import EntropyNormalizer

    run = tmp_path / "run"
    generate_dataset(run / "scenes", num_scenes=6, seed=0, test_fraction=0.5, image_hw=(16, 16),
                     progress=False)
    model = UnifiedModel(ModelConfig(tokenizer=TokenizerConfig(image_hw=(16, 16), codebook_size=16), dim=16,
                                     num_layers=1, num_heads=2))
    normalizer = EntropyNormalizer()
    normalizer.calibrate(torch.tensor([1.0, 1.2]), torch.tensor([2.0, 3.0]))
    save_checkpoint(run / "stage1", model, normalizer, extra={"complete": True})
    return run


def test_notebook_runs_on_a_run_with_stage_1_only(small_run, monkeypatch):
    nb = _execute(small_run, monkeypatch)
    text = _text(nb)
    assert "bonus of the expert" in text and "correlation between L2 and bonus" in text
    assert "no GRPO checkpoint" in text
    assert (small_run / "plots" / "bonus_vs_l2.png").is_file()
