"""lineslam ``features``: scans to straight lines with random and systematic uncertainty.

Pure numpy (plus compiled kernels, imported on first use); no I/O. Implements Diosi & Kleeman,
"Uncertainty of Line Segments Extracted from Static SICK PLS Laser Scans", ACRA 2003.
"""

from features.errors import FeatureError, LineslamError, one_line
from features.extraction import ExtractionConfig, LineFeature, extract_lines
from features.geometry import (
    Pose2,
    line_through_points,
    line_to_child,
    line_to_parent,
    normalize_line,
    wrap_angle,
)
from features.noise import NoisePolicy, line_covariances
from features.polar_fit import LineFit, fit_line, fit_lines, line_ranges
from features.scan import Scan
from features.systematic import (
    BIAS_PARAMETERS,
    SystematicBound,
    SystematicParams,
    bias_sensitivities,
    closed_form_bound,
    constant_bias_closed_form,
    incidence_bias_closed_form,
    range_bias_closed_form,
    systematic_bound,
)

__all__ = [
    "BIAS_PARAMETERS",
    "bias_sensitivities",
    "ExtractionConfig",
    "FeatureError",
    "LineFeature",
    "LineFit",
    "LineslamError",
    "NoisePolicy",
    "one_line",
    "Pose2",
    "Scan",
    "SystematicBound",
    "SystematicParams",
    "closed_form_bound",
    "constant_bias_closed_form",
    "extract_lines",
    "fit_line",
    "fit_lines",
    "incidence_bias_closed_form",
    "line_covariances",
    "line_ranges",
    "line_through_points",
    "line_to_child",
    "line_to_parent",
    "normalize_line",
    "range_bias_closed_form",
    "systematic_bound",
    "wrap_angle",
]
