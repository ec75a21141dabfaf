"""The layouts bundled with the HIL (fssim .yaml and EUFS .csv files; SOURCES.md says where each
comes from) and the built-in default: `DEFAULT_TRACK`, Formula Student Germany, the demo's, the
tests' and the benches' track. Nothing heavy is imported here: the CLI reads it at start-up."""

from pathlib import Path

DEFAULT_TRACK = Path(__file__).parent / "FSG.yaml"
