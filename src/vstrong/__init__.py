"""vstrong: visual self-supervised traversability learning for off-road robots.

After V-STRONG (Jung et al., ICRA 2024). See README.md and docs/architecture.md.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("vstrong")
except PackageNotFoundError:  # running from a source tree without an install
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
