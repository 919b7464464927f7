"""Every ```python block of README.md runs as written, in order, in a fresh interpreter."""

import pathlib
import re
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_readme_python_blocks_run(tmp_path):
    text = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert len(blocks) >= 2, "README.md should hold the first-solve and the own-factor examples"
    script = tmp_path / "readme_blocks.py"
    script.write_text("\n\n".join(blocks))
    out = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True, text=True, timeout=1500)
    assert out.returncode == 0, out.stderr[-3000:]
    # the own-factor example prints its solve, the bias marginal, the batch and the gradient
    assert "status 0" in out.stdout and "batch costs" in out.stdout and "d loss / d sigma_gps" in out.stdout
    bias = float(re.search(r"bias ([-\d.e]+) \+- ([-\d.e]+)", out.stdout).group(1))
    assert abs(bias - 0.3) < 0.15
