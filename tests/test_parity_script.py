"""benchmarks/parity.py runs every golden comparison and reports all of them within tolerance."""

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_parity_script_reports_every_stage_ok(capsys):
    spec = importlib.util.spec_from_file_location("parity", ROOT / "benchmarks" / "parity.py")
    parity = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(parity)
    rc = parity.main([])
    lines = capsys.readouterr().out.strip().splitlines()
    assert not [ln for ln in lines if ln.startswith("FAIL")]
    last = lines[-1]
    assert last.startswith("parity: keys=462/462 stages_ok=") and rc == 0
    ok, total = last.split("stages_ok=")[1].split()[0].split("/")
    assert ok == total and int(total) >= 80
