"""``vstrong synth``: generate a synthetic off-road driving log."""

from __future__ import annotations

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
    quiet: bool = False,
) -> int:
    """Generate a synthetic off-road driving log (RGB, depth, labels, poses, BEV map).

    A procedural world of the chosen biome is generated from the seed, a simulated driver
    drives it (on the trail, or off-trail between the obstacles) and every frame is
    rendered. The log folder also gets preview.png, a contact sheet of RGB / depth /
    labels. The same options always give a byte-identical log.

    --cameras picks the camera rig: front (the default: one camera, a one-camera log),
    ring4 (front, left, right, rear), ring6, a comma list of camera names (front, left,
    right, rear, front_left, front_right, rear_left, rear_right) or a rig YAML file; a rig
    writes one rig log with every camera rendered at every frame time, each with its own
    exact ego mask (the own vehicle's body as that camera sees it).

    Args:
        out: the log folder to write.
        config: what to simulate (biome: forest-trail, desert, grass-hills or a YAML spec).
        overwrite: replace an existing vstrong log (or empty folder) at OUT; any other
            folder or file there is never replaced.
        quiet: no progress output.
    """
    # Input mistakes (bad config values or biome, an output that may not be replaced or
    # is busy) are UserErrors, which the dispatcher prints as one line.
    path = synthesize(config, out, overwrite=overwrite, progress=not quiet)
    rig = f", cameras {config.cameras}" if config.is_rig else ""
    print(
        f"wrote {path} ({config.frames} frames{rig}, biome {config.biome}, seed {config.seed}); "
        f"preview: {path / 'preview.png'}"
    )
    return 0
