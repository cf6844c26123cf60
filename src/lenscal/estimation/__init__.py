"""Estimation machinery shared by every method: one Levenberg-Marquardt solver (:mod:`.lm`), the
pinhole model on ideal pixels (:mod:`.pinhole`: projection, homographies, Zhang, PnP), the
projective invariants of the board (:mod:`.invariants`) and small linear algebra (:mod:`.linalg`).

Pure numpy/scipy (OpenCV only for a few closed forms); nothing here knows about distortion models
beyond the duck-typed interface of :class:`lenscal.models.DistortionModel`.
"""
