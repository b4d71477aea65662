"""Issue 17 §4 for `chi0 serve`: a bind address that is not on this machine is one line, not a traceback."""

from __future__ import annotations

from chi0.cli.main import main


def test_serve_on_an_address_not_on_this_machine_is_one_line(capsys, tiny_checkpoint):
    code = main(["serve", "--policy", str(tiny_checkpoint), "--host", "203.0.113.7", "--port", "0"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and "Traceback" not in "\n".join(err)
    assert err[-1].startswith("chi0: error:") and "203.0.113.7" in err[-1] and "cannot listen" in err[-1]
