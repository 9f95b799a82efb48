import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "tests" / "data"
QUAKES = DATA / "quakes"
SAMPLES = ROOT / "samples"

sys.path.insert(0, str(Path(__file__).resolve().parent))
