"""The driving-log format (docs/log-format.md): reader, writer, validation, importers."""

from vstrong.logs.errors import (
    BevMapError,
    CorruptImageError,
    FormatVersionError,
    ImageSizeError,
    LogError,
    LogFormatError,
    MissingFileError,
    OutputExistsError,
    PathOutsideLogError,
    PoseError,
    TableError,
    TimestampError,
)
from vstrong.logs.fingerprint import log_fingerprint
from vstrong.logs.format import (
    FORMAT_VERSION,
    IGNORED,
    NON_TRAVERSABLE,
    TRAVERSABLE,
    BevMap,
    DepthSpec,
    LogMeta,
    Ontology,
    OntologyClass,
    VehicleGeometry,
)
from vstrong.logs.ground import GroundFitConfig, GroundPlane, fit_ground_plane
from vstrong.logs.log import Frame, Log, ValidationReport, open_log, validate
from vstrong.logs.writer import LogWriter

__all__ = [
    "FORMAT_VERSION",
    "IGNORED",
    "NON_TRAVERSABLE",
    "TRAVERSABLE",
    "BevMap",
    "BevMapError",
    "CorruptImageError",
    "DepthSpec",
    "FormatVersionError",
    "Frame",
    "GroundFitConfig",
    "GroundPlane",
    "ImageSizeError",
    "Log",
    "LogError",
    "LogFormatError",
    "LogMeta",
    "LogWriter",
    "MissingFileError",
    "Ontology",
    "OntologyClass",
    "OutputExistsError",
    "PathOutsideLogError",
    "PoseError",
    "TableError",
    "TimestampError",
    "ValidationReport",
    "VehicleGeometry",
    "fit_ground_plane",
    "log_fingerprint",
    "open_log",
    "validate",
]
