"""Run every benchmark in this folder, one after the other."""

import runpy
import sys
from pathlib import Path

here = Path(__file__).parent
for script in sorted(here.glob("bench_*.py")):
    print(f"\n== {script.name}")
    sys.argv = [str(script)]
    runpy.run_path(str(script), run_name="__main__")
