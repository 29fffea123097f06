"""From a trained model to trusted loop closures: `Localizer`, map bundles, whole recordings.

`localizer` (raw scans -> top-K places with a calibrated decision, a growing map), `bundle`
(a portable map folder), `session` (loop closure and localisation over a recording, with the
benchmark's metrics when it has poses), `route` (the route figure). docs/localization.md.
"""

from ualpr.localize.localizer import Candidate, Localization, Localizer

__all__ = ["Candidate", "Localization", "Localizer"]
