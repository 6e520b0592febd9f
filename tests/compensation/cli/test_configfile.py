"""A command's config file is checked whole before the command does anything."""

import pytest

from ronaf.compensation.cli import main


@pytest.mark.parametrize("toml, said", [
    ('[saftey]\nforce_limit = 30\n', "[saftey]: unknown table (did you mean [safety]?"),
    ('[safety]\nforce_limit = "35 N"\n', "[safety] force_limit = '35 N': a number expected"),
    ('[safety]\nforce_limt = 35\n', "[safety]: unknown key 'force_limt'"),
    ('[plan]\nlayer_depth_mm = -1\n', "[plan]: layer_depth must be within"),
    ('[plan]\nlayer_depth = 1\n', "unknown option 'layer_depth'; the option is 'layer_depth_mm', in mm"),
    ('[plan]\nentry = 3\n', "[plan] entry = 3: a string expected"),
    ('[sim]\nft_noise_n = "loud"\n', "[sim] ft_noise_n = 'loud': a number expected"),
    ('[realtime]\npriority = 200\n', "[realtime]: real-time priority must be 1-99"),
    ('[wire]\nprofile = "dds"\n', "wire profile must be one of"),
    ('safety = 3\n', "safety = 3: a table [safety] expected"),
    ('[registration]\ntouch_points = 2\n', "[registration] touch_points = 2: 0 (landmarks only) or 3 to 32 expected"),
    ('[registration]\ntouch_force_n = 50\n', "[registration] touch_force_n = 50: a number from 0.5 to 10 expected"),
    ('[registration]\ntouches = 8\n', "[registration]: unknown keys ['touches']"),
])
@pytest.mark.parametrize("command", [["serve", "--duration", "0.1"], ["dry-run", "--out", "never"], ["sim", "--duration", "0.1"]])
def test_every_command_names_what_is_wrong_before_it_starts(tmp_path, capsys, toml, said, command):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(toml)
    assert main(command + ["--config", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert said in err and str(cfg) in err, err
    assert not (tmp_path / "never").exists()


def test_a_file_of_random_bytes_is_not_an_stl(tmp_path, capsys):
    import numpy as np

    bad = tmp_path / "implant.stl"
    bad.write_bytes(np.random.default_rng(0).bytes(3000))
    assert main(["plan", str(bad), "--out", str(tmp_path / "plan")]) == 2
    err = capsys.readouterr().err
    assert f"{bad} is not an STL file" in err and "3000" in err, err
    assert not (tmp_path / "plan").exists()
