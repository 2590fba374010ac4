"""--config run.toml: option values from a file, the command line overriding it, and the options
a run used written beside its output (and read back)."""
from __future__ import annotations

import h5py
import pytest
from typer.testing import CliRunner

from cli import factory_app, learn_app
from factory.common.configfile import config_path, read_config, write_config

KNOWN = ["problem", "n", "jobs", "out", "seed", "lr_final"]


def test_read_config_tables_override_the_top_level_and_keys_are_spelled_either_way(tmp_path, capsys):
    p = tmp_path / "run.toml"
    p.write_text('problem = "lq"\nn = 3\nepochs = 5\n[generate]\nn = 4\n"lr-final" = 1e-5\n[pretrain]\nn = 99\n')
    assert read_config(str(p), "generate", KNOWN) == {"problem": "lq", "n": 4, "lr_final": 1e-5}
    assert "epochs not used by generate" in capsys.readouterr().err  # named, not dropped silently


@pytest.mark.parametrize("text, msg", [("[generate]\nbogus = 1\n", "[generate] 'bogus' is not an option of generate"),
                                       ("n = = 3\n", "is not TOML"), ("generate = 3\n", "'generate' must be a table")])
def test_bad_config_files_are_one_line_errors(tmp_path, text, msg):
    p = tmp_path / "run.toml"
    p.write_text(text)
    with pytest.raises(ValueError, match=msg.replace("[", r"\[").replace("]", r"\]")):
        read_config(str(p), "generate", KNOWN)
    with pytest.raises(ValueError, match="does not exist"):
        read_config(str(tmp_path / "none.toml"), "generate", KNOWN)


def test_written_values_read_back_equal(tmp_path):
    out = tmp_path / "a.h5"
    out.write_text("")
    values = {"problem": "lq", "n": 3, "lr_final": 1e-5, "out": str(out), "seed": None}
    path = write_config(str(out), "ocfactory", "generate", values)
    assert path == config_path(str(out)) == str(tmp_path / "a.config.toml")
    assert read_config(path, "generate", KNOWN) == {k: v for k, v in values.items() if v is not None}


def test_generate_from_a_config_file_the_command_line_overrides_it(tmp_path):
    cfg = tmp_path / "run.toml"
    cfg.write_text('problem = "lq"\n[generate]\nn = 3\nseed = 5\njobs = 1\n')
    runner = CliRunner()
    r = runner.invoke(factory_app, ["generate", "--config", str(cfg), "--n", "2", "--out", str(tmp_path / "a.h5"), "-q"])
    assert r.exit_code == 0, r.output
    with h5py.File(tmp_path / "a.h5") as f:
        assert len(f["J"]) == 2 and int(f.attrs["seed"]) == 5  # n from the command line, seed from the file
    used = read_config(str(tmp_path / "a.config.toml"), "generate", KNOWN + ["quiet"])
    assert used["n"] == 2 and used["seed"] == 5 and used["problem"] == "lq"
    # the options the run used reproduce it
    r = runner.invoke(factory_app, ["generate", "--config", str(tmp_path / "a.config.toml"), "--out",
                                    str(tmp_path / "b.h5")])
    assert r.exit_code == 0, r.output
    with h5py.File(tmp_path / "a.h5") as a, h5py.File(tmp_path / "b.h5") as b:
        assert (a["x0"][()] == b["x0"][()]).all()


def test_a_required_option_may_come_from_the_file_and_is_named_when_missing(tmp_path):
    r = CliRunner().invoke(learn_app, ["pretrain", "--out", str(tmp_path / "p.pt")])
    assert r.exit_code == 2 and r.output.strip() == "error: missing option --data (give it on the command line or in a --config file)"
    cfg = tmp_path / "run.toml"
    cfg.write_text(f'[pretrain]\ndata = "{tmp_path / "none.h5"}"\n')
    r = CliRunner().invoke(learn_app, ["pretrain", "--config", str(cfg), "--out", str(tmp_path / "p.pt")])
    assert r.exit_code == 2 and "none.h5" in r.output and not (tmp_path / "p.config.toml").exists()
