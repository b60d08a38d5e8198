"""Plants, primary model-based detectors and attacks of the paper (Sections II-IV), in-process.

Everything here is pure, seeded numpy, usable one step at a time so that a streaming process
can wrap it::

    y = plant.step()                        # true output y[k]
    y_tilde = attack.apply(k, y)            # corrupted output y~[k]
    x_hat, z_p, g_p = observer.update(y_tilde)   # primary detector (eq. 3)

Modules: :mod:`.lti` (mass-spring), :mod:`.ieee14` (swing dynamics), :mod:`.observer`
(Luenberger + chi-square), :mod:`.ekf` (Joseph-form EKF), :mod:`.attacks`, :mod:`.metrics`,
:mod:`.reproduce` (``fmguard reproduce``), :mod:`.figures`.
"""

from .base import ShapeError, SimulatorError

__all__ = ["ShapeError", "SimulatorError"]
