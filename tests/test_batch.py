"""scripts/batch_synthesize.py: a folder of audio → videos + npz; failures reported and skipped,
resumable (complete outputs skipped, a missing half redone), the dask path on a local cluster."""

from __future__ import annotations

import importlib.util
import logging
import re
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from test_cli import Unwritable
from test_pipeline import cut, tiny_head

from facetorch.errors import InputError, ModelFileError
from facetorch.io.audio import SAMPLE_RATE, save_wav

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "batch_synthesize.py"


def _load_script():
    spec = importlib.util.spec_from_file_location("batch_synthesize", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


batch = _load_script()


@pytest.fixture(scope="module")
def model_path(synth, tmp_path_factory) -> Path:
    return tiny_head(synth).save(tmp_path_factory.mktemp("model") / "tiny.pt")


@pytest.fixture(scope="module")
def in_dir(real, synth, tmp_path_factory) -> Path:
    """Three short speech files of three kinds, one corrupt file, and things that are not inputs."""
    d = tmp_path_factory.mktemp("in")
    cut(
        real / "audio" / "imagine_48k_24bit_stereo.wav", d / "imagine_48k_24bit_stereo.wav", 1.2
    )  # 24-bit stereo 48 kHz
    cut(real / "audio" / "RD_Radio31_000.wav", d / "radio.flac", 1.0)  # 16 kHz stereo, as FLAC
    save_wav(d / "synthetic.wav", synth(4.0, 64, 0, 0).audio[:SAMPLE_RATE], SAMPLE_RATE)  # 32 kHz float
    (d / "corrupt.wav").write_bytes(b"RIFF\x00\x00\x00\x00WAVEjunk" * 10)
    (d / "notes.txt").write_text("not audio")
    (d / ".hidden.wav").write_bytes(b"a half-copied file")
    return d


def test_batch_reports_the_corrupt_file_and_resumes(model_path, in_dir, tmp_path, capsys):
    out = tmp_path / "out"
    status = batch.main([str(model_path), str(in_dir), str(out), "--workers", "2"])
    captured = capsys.readouterr()
    assert status == 1
    failures = [line for line in captured.err.splitlines() if line.startswith("batch_synthesize: failed:")]
    assert len(failures) == 1 and str(in_dir / "corrupt.wav") in failures[0]
    assert "3 synthesised, 0 skipped (already complete), 1 failed" in captured.out and "files/s" in captured.out
    stems = ["imagine_48k_24bit_stereo", "radio", "synthetic"]
    assert sorted(p.name for p in out.iterdir()) == sorted([f"{s}.mp4" for s in stems] + [f"{s}.npz" for s in stems])
    frames = {s: np.load(out / f"{s}.npz")["face_c"].shape[0] for s in stems}
    assert frames == {"imagine_48k_24bit_stereo": 30, "radio": 25, "synthetic": 25}
    # the second run skips the three (and reports the corrupt file again)
    again = batch.run_batch(model_path, in_dir, out, workers=2)  # one file to do: no pool
    assert (len(again.done), len(again.skipped), len(again.failed), again.exit_status) == (0, 3, 1, 1)
    # an output pair with a half missing is not done: exactly that file is redone
    (out / "radio.npz").unlink()
    redo = batch.run_batch(model_path, in_dir, out, workers=1)
    assert [Path(d["audio"]).name for d in redo.done] == ["radio.flac"] and len(redo.skipped) == 2


def test_batch_on_a_dask_local_cluster_matches(model_path, in_dir, tmp_path):
    """Two dask workers at a scheduler address, the same per-file function, the same outputs.

    The workers are threads of this process (``processes=False``): spawning two worker
    processes that each import torch costs more than the two files' work."""
    distributed = pytest.importorskip("dask.distributed")
    good = tmp_path / "in"
    good.mkdir()
    for name in ("radio.flac", "synthetic.wav"):
        shutil.copy(in_dir / name, good / name)
    dask_out, process_out = tmp_path / "dask", tmp_path / "process"
    threads = torch.get_num_threads()  # the workers set it, and they share this process
    try:
        with distributed.LocalCluster(
            n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None
        ) as cluster:
            summary = batch.run_batch(
                model_path, good, dask_out, workers=2, executor="dask", scheduler=cluster.scheduler_address
            )
            assert len(cluster.scheduler_info["workers"]) == 2
    finally:
        torch.set_num_threads(threads)
    assert (len(summary.done), summary.exit_status) == (2, 0) and summary.files_per_second > 0
    batch.run_batch(model_path, good, process_out, workers=1)
    for stem in ("radio", "synthetic"):
        a, b = np.load(dask_out / f"{stem}.npz"), np.load(process_out / f"{stem}.npz")
        for key in a.files:
            np.testing.assert_allclose(a[key], b[key], rtol=1e-5, atol=1e-4)  # thread counts differ


def _lines(err: str) -> list[str]:
    """What stderr says, without the progress bar's redrawings."""
    return [part for part in re.split(r"[\r\n]+", err) if part.strip() and not re.match(r"\s*batch: +\d+%\|", part)]


def test_a_failing_file_on_dask_is_one_line(model_path, in_dir, tmp_path, capfd):
    """The task returns the failure, so no worker logs it (with its traceback) before our line;
    --scheduler alone picks the dask executor."""
    distributed = pytest.importorskip("dask.distributed")
    bad = tmp_path / "in"
    bad.mkdir()
    shutil.copy(in_dir / "corrupt.wav", bad / "corrupt.wav")
    threads = torch.get_num_threads()
    logged: list[logging.LogRecord] = []  # the workers are threads here: their log is this process's
    catch = logging.Handler(logging.WARNING)
    catch.emit = logged.append
    worker_log = logging.getLogger("distributed.worker")
    worker_log.addHandler(catch)
    try:
        with distributed.LocalCluster(
            n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None
        ) as cluster:
            capfd.readouterr()
            status = batch.main(
                [str(model_path), str(bad), str(tmp_path / "out"), "--scheduler", cluster.scheduler_address]
            )
            err = capfd.readouterr().err
    finally:
        worker_log.removeHandler(catch)
        torch.set_num_threads(threads)
    assert status == 1 and [r.getMessage() for r in logged] == []
    lines = _lines(err)
    assert len(lines) == 1 and lines[0].startswith(f"batch_synthesize: failed: {bad / 'corrupt.wav'}: unreadable"), err
    assert "Traceback" not in err and "distributed" not in err, err


def test_batch_dask_refusals(model_path, in_dir, tmp_path, monkeypatch, capsys):
    assert (
        batch.main(
            [
                str(model_path),
                str(in_dir),
                str(tmp_path / "out"),
                "--executor",
                "process",
                "--scheduler",
                "tcp://127.0.0.1:1",
            ]
        )
        == 2
    )
    assert "--scheduler tcp://127.0.0.1:1 is a dask scheduler; the process executor has none" in _error_line(capsys)
    monkeypatch.setitem(sys.modules, "dask", None)  # as if not installed: importing it raises ImportError
    monkeypatch.setitem(sys.modules, "dask.distributed", None)
    assert batch.main([str(model_path), str(in_dir), str(tmp_path / "out"), "--executor", "dask"]) == 2
    assert _error_line(capsys) == "batch_synthesize: error: --executor dask needs dask: pip install 'facetorch[dask]'\n"
    assert not (tmp_path / "out").exists()


def test_batch_bad_arguments(model_path, tmp_path):
    with pytest.raises(InputError, match="no such input folder"):
        batch.run_batch(model_path, tmp_path / "none", tmp_path / "out")
    (tmp_path / "a.wav").write_bytes(b"")
    (tmp_path / "a.mp3").write_bytes(b"")
    with pytest.raises(InputError, match="would both write a.mp4"):
        batch.run_batch(model_path, tmp_path, tmp_path / "out")
    with pytest.raises(InputError, match="workers"):
        batch.run_batch(model_path, tmp_path, tmp_path / "out", workers=0)
    with pytest.raises(ModelFileError, match="no such model file"):
        batch.run_batch(tmp_path / "none.pt", tmp_path, tmp_path / "out")
    assert batch.main([str(tmp_path / "none.pt"), str(tmp_path), str(tmp_path / "out")]) == 2


def _error_line(capsys) -> str:
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("batch_synthesize: error: ") and "Traceback" not in err, err
    return err


def test_batch_refusals_name_the_path_and_make_no_output_folder(model_path, in_dir, tmp_path, capsys):
    afile = tmp_path / "afile"
    afile.write_text("a file")
    assert batch.main([str(model_path), str(in_dir), str(afile)]) == 2
    assert f"{afile}: is a file, not an output folder" in _error_line(capsys)
    assert batch.main([str(model_path), str(afile), str(tmp_path / "out")]) == 2
    assert f"{afile}: is a file, not an input folder" in _error_line(capsys)
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "notes.txt").write_text("not audio")
    assert batch.main([str(model_path), str(empty), str(tmp_path / "out")]) == 2
    assert f"{empty}: no audio or media files" in _error_line(capsys)
    assert batch.main([str(model_path), str(in_dir), f"{in_dir}/."]) == 2
    assert "is both IN_DIR and OUT_DIR" in _error_line(capsys)
    assert batch.main([str(model_path), str(in_dir), str(tmp_path / "out"), "--workers", "0"]) == 2
    assert "--workers: must be at least 1" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "empty"]


def test_batch_unreachable_scheduler_is_refused_before_the_output_folder(model_path, in_dir, tmp_path):
    dask = pytest.importorskip("dask")
    pytest.importorskip("dask.distributed")
    with (
        dask.config.set({"distributed.comm.timeouts.connect": "0.5s"}),
        pytest.raises(InputError, match="cannot reach the dask scheduler at tcp://127.0.0.1:1"),
    ):
        batch.run_batch(model_path, in_dir, tmp_path / "out", executor="dask", scheduler="tcp://127.0.0.1:1")
    assert not (tmp_path / "out").exists()


def test_batch_help_describes_every_argument_in_plain_text(capsys):
    actions = [a for a in batch.build_parser()._actions if a.dest != "help"]
    assert {a.dest for a in actions} >= {
        "model",
        "in_dir",
        "out_dir",
        "workers",
        "executor",
        "scheduler",
        "trellis",
        "parent",
    }
    for action in actions:
        assert action.help, action.dest
        if action.default is not None and action.dest != "workers":  # workers: "cores / 2", not a number
            assert f"default {action.default}" in action.help, action.dest
    assert batch.main(["--help"]) == 0
    text = capsys.readouterr().out
    assert "``" not in text and ":func:" not in text and ":mod:" not in text
    assert "example:\n  .venv/bin/python scripts/batch_synthesize.py " in text


def test_a_full_stdout_is_one_error_line_and_a_closed_one_is_quiet(model_path, tmp_path, monkeypatch, capsys):
    import errno

    in_dir = tmp_path / "in"
    in_dir.mkdir()
    (in_dir / "corrupt.wav").write_bytes(b"RIFF\x00\x00\x00\x00WAVEjunk" * 10)  # quick: nothing to synthesise
    args = [str(model_path), str(in_dir), str(tmp_path / "out"), "--workers", "1"]
    with monkeypatch.context() as m:
        m.setattr(sys, "stdout", Unwritable(OSError(errno.ENOSPC, "No space left on device")))
        assert batch.main(args) == 2
    err = capsys.readouterr().err
    assert err.endswith("batch_synthesize: error: cannot write to standard output: No space left on device\n"), err
    assert "Traceback" not in err
    with monkeypatch.context() as m:
        m.setattr(sys, "stdout", Unwritable(BrokenPipeError(errno.EPIPE, "Broken pipe")))
        assert batch.main(args) == 141
    assert "error" not in capsys.readouterr().err
