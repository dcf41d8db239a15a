"""``vstrong experiment paper``."""

from __future__ import annotations

from pathlib import Path

from vstrong.experiments import PaperConfig, run_paper


def paper(
    out: Path,
    quick: bool = False,
    config: PaperConfig = PaperConfig(),  # noqa: B008 - tyro reads the default as flags
    quiet: bool = False,
) -> int:
    """Run the V-STRONG paper's experiments on the synthetic biomes.

    Table I (pixel metrics per method and biome), Table II (collision rate), Table III
    (in-domain vs zero-shot vs few-shot from forest-trail), Table IV (mask ablation) and the
    spread of V-STRONG's AUROC over training seeds, written as tables.md, tables.json and
    index.html (linking every evaluation report) into --out. About 35 minutes on 2 cores;
    --quick takes a few minutes. Interrupted runs resume from what is cached in --out.

    Args:
        out: output folder.
        quick: small logs and few planning runs (a few minutes).
        config: sizes of the experiment (ignored where --quick sets them).
        quiet: no progress output.
    """
    cfg = PaperConfig.quick() if quick else config
    result = run_paper(out, cfg, progress=not quiet)
    print((out / "tables.md").read_text())
    print(f"tables: {out / 'tables.md'}  page: {out / 'index.html'}  ({result['seconds']:.0f} s)")
    return 0
