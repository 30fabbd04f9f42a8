"""Geometry: SE(3) in numpy and torch, pinhole cameras, the differentiable inverse warp.

Conventions (pinned by tests against gtsam):

* ``T_w_i`` is the 4x4 pose of camera i in the world (camera-i coordinates -> world).
* ``T_i->j := T_w_i^-1 @ T_w_j`` is frame j expressed in frame i, i.e. gtsam's
  ``Pose3(T_w_i).between(Pose3(T_w_j))``; composition reads left to right,
  ``T_i->k = T_i->j @ T_j->k``; a point of camera j maps into camera i by ``p_i = T_i->j p_j``.
* Pose vector layout: ``[tx, ty, tz, rx, ry, rz]``, translation then axis-angle rotation,
  with ``T = [[R(r), t], [0, 1]]`` (see :func:`lvo.geometry.se3.vec_to_mat`).
* Twist layout for exp/log: ``[v, w]`` (translation part first).  gtsam's tangent is
  ``[w, v]``: convert only with :func:`lvo.geometry.se3.twist_to_gtsam` / ``twist_from_gtsam``.
"""

import logging

logger = logging.getLogger(__name__)
