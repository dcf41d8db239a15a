"""``vstrong synth``: generate a synthetic off-road driving log."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import tyro

from vstrong.sim import SimConfig, synthesize


def synth(
    out: Path,
    # name="" (not OmitArgPrefixes) keeps the nested randomisation flags prefixed:
    # --frames, --seed ..., but --randomisation.overcast, not a bare --overcast.
    config: Annotated[SimConfig, tyro.conf.arg(name="")] = SimConfig(),  # noqa: B008 - frozen
    overwrite: bool = False,
    progress: bool = True,
) -> int:
    """Generate a synthetic off-road driving log (RGB, depth, labels, poses, BEV map).

    A procedural world of the chosen biome is generated from the seed, a simulated driver
    drives it (on the trail, or off-trail between the obstacles) and every frame is
    rendered. The log folder also gets preview.png, a contact sheet of RGB / depth /
    labels. The same options always give a byte-identical log.

    Args:
        out: the log folder to write.
        config: what to simulate (biome: forest-trail, desert, grass-hills or a YAML spec).
        overwrite: replace an existing log at OUT.
        progress: show a progress bar.
    """
    from vstrong.sim.biome import BiomeError

    try:
        path = synthesize(config, out, overwrite=overwrite, progress=progress)
    except BiomeError as e:
        print(f"vstrong synth: error: {e}", file=sys.stderr)
        return 2
    except (ValueError, RuntimeError) as e:
        print(f"vstrong synth: error: {e}", file=sys.stderr)
        return 2
    print(
        f"wrote {path} ({config.frames} frames, biome {config.biome}, seed {config.seed}); "
        f"preview: {path / 'preview.png'}"
    )
    return 0
