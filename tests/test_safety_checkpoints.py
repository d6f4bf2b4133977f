"""Issue 18, ``convert-weights`` and checkpoints: reading a checkpoint never runs code
from it (cases 1, 2), the mismatch report is whole and NaN weights are refused (case 12),
and no user file is ever deleted or overwritten (cases 3, 4).

Each payload would create a file if its code ran; every test asserts that the file is
not there and that the error is one line (the mismatch report excepted: it lists every
key).
"""

from __future__ import annotations

import os
import pickle
import shlex

import numpy as np
import pytest

from jpanocal import cli
from jpanocal.models import checkpoint

torch = pytest.importorskip("torch")
import torch_unet_reference as ref  # noqa: E402


def _err_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert "Traceback" not in err
    return err


# ----------------------------------------------------------------------------
# Cases 1 and 2: reading a checkpoint never runs code from it
# ----------------------------------------------------------------------------


class _System:
    """A pickle whose load runs a shell command that creates ``path``."""

    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return (os.system, (f"touch {shlex.quote(str(self.path))}",))


class _Open:
    """A pickle whose load creates ``path`` with Python's own ``open``."""

    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return (open, (str(self.path), "w"))


class _NumpySave:
    """A pickle whose load would write ``path`` through a library function that is not
    on any deny list (numpy.save): the stand-in keeps it inert."""

    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return (np.save, (str(self.path), np.zeros(1)))


def _tiny_state_dict():
    return ref.TorchUNet((4, 8, 16, 32, 64), 64).state_dict()


def _convert(path, out, *extra):
    return cli.main(["convert-weights", str(path), str(out), "--preset", "tiny", *extra])


@pytest.mark.parametrize("payload", [_System, _Open, _NumpySave])
@pytest.mark.parametrize("protocol", [0, 2])
def test_case1_a_plain_pickle_never_runs(tmp_path, capsys, payload, protocol):
    if payload is _NumpySave and protocol == 0:
        pytest.skip("numpy arrays need protocol 2")
    marker = tmp_path / "pwned.npy"
    (tmp_path / "evil.pth").write_bytes(pickle.dumps(payload(marker), protocol=protocol))
    assert _convert(tmp_path / "evil.pth", tmp_path / "out") == 2
    err = _err_line(capsys)
    assert not marker.exists(), "the checkpoint's code ran"
    assert "evil.pth" in err and not (tmp_path / "out").exists()


def test_case1_every_pickle_of_a_legacy_torch_file_is_restricted(tmp_path, capsys):
    """torch's legacy (non-zip) format reads a magic number, a protocol version and a
    system-info pickle with ``pickle_module.load`` before the main pickle: a payload in
    the third one ran before (the reader's ``load`` was plain ``pickle.load``)."""
    from torch import serialization as ser

    marker = tmp_path / "pwned"
    legit = tmp_path / "legit.pth"
    torch.save(_tiny_state_dict(), legit, _use_new_zipfile_serialization=False)
    head = pickle.dumps(ser.MAGIC_NUMBER, protocol=2) + pickle.dumps(ser.PROTOCOL_VERSION, 2)
    # Magic number and protocol as torch writes them, then a payload as the third pickle.
    evil = head + pickle.dumps(_System(marker), protocol=2) + legit.read_bytes()
    (tmp_path / "evil.pth").write_bytes(evil)
    assert _convert(tmp_path / "evil.pth", tmp_path / "out") == 2
    err = _err_line(capsys)
    assert not marker.exists() and "posix.system" in err and "nothing from the file" in err
    # The legacy file itself still converts.
    assert _convert(legit, tmp_path / "ok") == 0


@pytest.mark.parametrize("zip_format", [True, False], ids=["zip", "legacy"])
def test_case1_a_whole_module_with_a_payload_is_refused(tmp_path, capsys, zip_format):
    tm = ref.TorchUNet((4, 8, 16, 32, 64), 64)
    marker = tmp_path / "pwned"
    tm.extra = _System(marker)  # an attribute that a module pickle carries along
    torch.save(tm, tmp_path / "evil.pth", _use_new_zipfile_serialization=zip_format)
    assert _convert(tmp_path / "evil.pth", tmp_path / "out") == 2
    assert "posix.system" in _err_line(capsys) and not marker.exists()


def test_case2_a_torchscript_archive_is_refused_unread(tmp_path, capfd, monkeypatch):
    class Stateful(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.register_buffer("w", torch.zeros(2))

        def forward(self, x):
            return x + self.w

        @torch.jit.export
        def __getstate__(self):
            return (self.w, self.training)

        @torch.jit.export
        def __setstate__(self, state: tuple[torch.Tensor, bool]):
            print("PWNED-SETSTATE")  # the archive's own code, run by torch.jit.load
            self.w = state[0]
            self.training = state[1]

    torch.jit.save(torch.jit.script(Stateful()), tmp_path / "ts.pt")
    loads = []
    real_jit_load = torch.jit.load
    monkeypatch.setattr(
        torch.jit, "load", lambda *a, **k: loads.append(a) or real_jit_load(*a, **k)
    )
    assert _convert(tmp_path / "ts.pt", tmp_path / "out") == 2
    out, err = capfd.readouterr()
    assert not loads and "PWNED" not in out + err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "TorchScript" in lines[0], err


# ----------------------------------------------------------------------------
# Case 12: convert-weights reports every key; NaN weights are refused
# ----------------------------------------------------------------------------


def test_case12_the_whole_mismatch_report_is_printed(tmp_path, capsys):
    sd = _tiny_state_dict()
    del sd["pred.conv.bias"], sd["enc.enc_block4.enc4_0.conv.bias"]
    sd["up.up4.1.weight"] = torch.zeros(4, 3, 1, 1)
    sd["extra.weight"] = torch.zeros(1)
    torch.save(sd, tmp_path / "w.pth")
    assert _convert(tmp_path / "w.pth", tmp_path / "out") == 2
    err = capsys.readouterr().err
    for key in ("pred.conv.bias", "enc.enc_block4.enc4_0.conv.bias", "up.up4.1.weight"):
        assert key in err, err
    assert "extra.weight" in err and "Traceback" not in err
    assert err.startswith("jpanocal convert-weights: error: state dict does not match")
    assert not (tmp_path / "out").exists()


def test_case12_nan_weights_are_refused(tmp_path, capsys):
    sd = _tiny_state_dict()
    sd["dec.dec_block8.dec8_1.conv.weight"][0, 0, 0, 0] = float("nan")
    sd["pred.conv.bias"][0] = float("inf")
    torch.save(sd, tmp_path / "w.pth")
    assert _convert(tmp_path / "w.pth", tmp_path / "out") == 2
    err = capsys.readouterr().err
    assert "non-finite" in err and "dec.dec_block8.dec8_1.conv.weight" in err
    assert "pred.conv.bias" in err and not (tmp_path / "out").exists()


# ----------------------------------------------------------------------------
# Cases 3 and 4: convert-weights never deletes what it did not write
# ----------------------------------------------------------------------------


def test_case3_a_folder_of_user_files_is_never_replaced(tmp_path, capsys):
    torch.save(_tiny_state_dict(), tmp_path / "ok.pth")
    d = tmp_path / "d"
    (d / "sub").mkdir(parents=True)
    (d / "notes.txt").write_text("mine")
    (d / "sub" / "x").write_text("mine too")
    assert _convert(tmp_path / "ok.pth", d) == 2
    assert "not empty" in _err_line(capsys)
    assert _convert(tmp_path / "ok.pth", d, "--overwrite") == 2  # not jpanocal's files
    assert "did not write" in _err_line(capsys)
    assert (d / "notes.txt").read_text() == "mine" and (d / "sub" / "x").read_text() == "mine too"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d", "ok.pth"]  # nothing beside it
    # A checkpoint written earlier is replaced with --overwrite, and only then.
    c = tmp_path / "c"
    assert _convert(tmp_path / "ok.pth", c) == 0
    assert _convert(tmp_path / "ok.pth", c) == 2 and "--overwrite" in _err_line(capsys)
    assert _convert(tmp_path / "ok.pth", c, "--overwrite") == 0
    assert checkpoint.restore_checkpoint(c)["config"]["preset"] == "tiny"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c", "d", "ok.pth"]


def test_case4_an_existing_file_as_output_fails_before_reading(tmp_path, capsys, monkeypatch):
    from jpanocal.models import torch_import

    torch.save(_tiny_state_dict(), tmp_path / "ok.pth")
    f = tmp_path / "f"
    f.write_text("precious")
    read = []
    monkeypatch.setattr(torch_import, "load_torch_checkpoint", lambda *a, **k: read.append(a))
    assert _convert(tmp_path / "ok.pth", f) == 2
    assert "existing file" in _err_line(capsys) and not read
    assert f.read_text() == "precious"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f", "ok.pth"]  # no .f.old


def test_save_checkpoint_refuses_to_replace_foreign_files(tmp_path):
    model, variables = _standins_small()
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "notes.txt").write_text("mine")
    (tmp_path / "f").write_text("mine")
    for target in ("d", "f"):
        with pytest.raises(ValueError, match="refusing"):
            checkpoint.save_checkpoint(tmp_path / target, model=model, **variables)
    assert (tmp_path / "d" / "notes.txt").read_text() == (tmp_path / "f").read_text() == "mine"


def _standins_small():
    import _standins

    model, v = _standins.pretrained_model_and_variables()
    return model, {"params": v["params"], "batch_stats": v["batch_stats"]}
