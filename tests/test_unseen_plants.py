"""`benchmarks.unseen_plants`: its NI4C options are checked before any fit runs."""

import pytest

from benchmarks import unseen_plants


@pytest.mark.parametrize("given, says", [
    (["foo=1"], "unknown NI4C options ['foo']"),
    (["boundary_steps"], "--options expects KEY=VALUE"),
])
def test_bad_options_are_a_usage_error_naming_what_was_expected(given, says, capsys, tmp_path):
    with pytest.raises(SystemExit) as exit_info:
        unseen_plants.main(["--options", *given, "--out", str(tmp_path / "out.json")])
    assert exit_info.value.code == 2
    assert says in capsys.readouterr().err
    assert not (tmp_path / "out.json").exists()
