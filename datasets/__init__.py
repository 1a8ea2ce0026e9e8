"""Bundled samples (see ``datasets/README.md``)."""

from pathlib import Path

#: The fountain sample: ``images/``, ``cameras.txt`` and the reference model ``gt/``.
FOUNTAIN_SAMPLE = Path(__file__).resolve().parent / "fountain_sample"
