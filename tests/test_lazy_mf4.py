"""python-can's MF4 backend is loaded for .mf4 files only (hil/lazy_mf4.py), in fresh processes: the test
process itself imported asammdf long ago."""
from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

pytest.importorskip("asammdf", reason="the mf4 extra (asammdf) is in the test extra; CI installs it")


def _python(code: str) -> str:
    done = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return done.stdout


def test_our_modules_import_python_can_without_asammdf():
    out = _python("""
        import sys
        import hil.trace.replay, hil.daemon.runner, hil.cli.main, plant_emulator.emulator
        import can
        print(sorted(m for m in ("asammdf", "pandas", "sympy", "canmatrix") if m in sys.modules))
        print(can.io.mf4.asammdf)
    """)
    assert out.split("\n")[:2] == ["[]", "None"]


def test_a_recorded_mf4_is_written_and_read_back_once_the_backend_is_loaded(tmp_path):
    out = _python(f"""
        import sys, time
        from hil.trace.recorder import TraceRecorder
        from hil.trace.reader import read_trace
        import can
        assert "asammdf" not in sys.modules
        rec = TraceRecorder({str(tmp_path / "t.mf4")!r})
        for i in range(3):
            rec.rx(can.Message(timestamp=1e9 + i * 1e-3, arbitration_id=0x100 + i, data=bytes([i, 7]),
                               is_extended_id=False))
        while rec.frames < 3:
            time.sleep(0.01)
        assert "asammdf" not in sys.modules  # live, the frames are spooled: asammdf only to write the file
        rec.close()
        assert "asammdf" in sys.modules
        assert can.MF4Writer is can.io.mf4.MF4Writer is can.io.logger.MESSAGE_WRITERS[".mf4"]
        frames = read_trace({str(tmp_path / "t.mf4")!r}).frames
        print([(hex(m.arbitration_id), bytes(m.data).hex()) for m in frames])
    """)
    assert out.strip() == "[('0x100', '0007'), ('0x101', '0107'), ('0x102', '0207')]"


def test_python_can_keeps_its_own_behaviour_when_asammdf_came_first():
    out = _python("""
        import asammdf, can, hil.trace.reader
        print(can.io.mf4.asammdf is asammdf)
    """)
    assert out.strip() == "True"


def test_the_backend_missing_is_an_error_naming_the_extra():
    out = _python("""
        import sys
        sys.modules["asammdf"] = None  # as if not installed
        from hil.lazy_mf4 import load_mf4_backend
        try:
            load_mf4_backend()
        except ImportError as exc:
            print(exc)
    """)
    assert "pip install 'vccs-hil[mf4]'" in out
