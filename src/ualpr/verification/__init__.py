"""Geometric verification: candidates of any method checked by registering the scans, with a
relative pose for every closure and an uncertainty from how well the scans agree. A stage after
`Method.match` that reads the clouds; it widens no method (docs/localization.md)."""

from ualpr.verification.geometry import ScanGeometry, scan_geometry, tilt_of
from ualpr.verification.options import VerifyOptions, load_verify_options
from ualpr.verification.verifier import NOT_VERIFIED, Verification, Verifier, rank

__all__ = ["NOT_VERIFIED", "ScanGeometry", "Verification", "Verifier", "VerifyOptions",
           "load_verify_options", "rank", "scan_geometry", "tilt_of"]
