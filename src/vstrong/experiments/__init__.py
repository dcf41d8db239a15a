"""The paper's experiments on synthetic biomes (Tables I-IV), as markdown, JSON and HTML."""

from vstrong.experiments.paper import PaperConfig, run_paper

__all__ = ["PaperConfig", "run_paper"]
