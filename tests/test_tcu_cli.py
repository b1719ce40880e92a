"""Command-line slips of ``rig tcu``, ``rig excite``, ``rig simulate`` and ``rig.codec.doc``."""

from __future__ import annotations

import pytest

from rig.cli import main
from rig.codec import doc


def test_an_unknown_excite_option_shows_the_excite_usage(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["excite", "--speed", "2", "mpc-id"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("usage: rig excite ")
    assert err.splitlines()[-1] == "rig excite: error: unrecognized arguments: --speed mpc-id"


@pytest.mark.parametrize(
    "argv",
    [
        ["tcu", "--timeout-ms", "nan"],
        ["tcu", "--timeout-ms", "inf"],
        ["excite", "mpc-id", "--timeout", "nan"],
    ],
)
def test_nan_and_infinite_timeouts_are_one_line_errors(argv, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and "must be positive and finite" in err[0]


def test_help_texts_have_no_doubled_percent_signs(capsys):
    for command in ("tcu", "excite", "simulate"):
        with pytest.raises(SystemExit):
            main([command, "--help"])
        assert "%%" not in capsys.readouterr().out


def test_codec_doc_without_the_dbc_is_one_line(tmp_path, capsys):
    missing = tmp_path / "gone.dbc"
    assert doc.main(["--dbc", str(missing), "-o", str(tmp_path / "m.md")]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and str(missing) in err[0] and "cannot load CAN matrix" in err[0]
    assert not (tmp_path / "m.md").exists()


def test_the_numba_compile_notice_depends_on_the_cache(monkeypatch, tmp_path):
    from rig.plant import Plant, kernel, load_params
    from rig.subparsers.tcu import plant_cache_is_cold

    Plant(load_params(), seed=0).step(10.0, 0.0)  # compiled (or loaded) and cached now
    assert not plant_cache_is_cold()
    cache_file = kernel.run._cache._cache_file
    monkeypatch.setattr(cache_file, "_index_path", str(tmp_path / "none.nbi"))
    assert plant_cache_is_cold()
