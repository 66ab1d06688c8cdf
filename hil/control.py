"""The computed-torque cascade of the paper, equations (4)–(9), in joint space.

    τ_c  = τ_m + τ̃_f + τ_fb                                   (4)
    τ_m  = M(q) q̈_r + C(q, q̇) q̇ + g(q) = rnea(q, q̇, q̈_r)       (5)  nominal model
    τ̃_f  = K_v q̇_r + K_c sign(q̇_r)                            (6)
    τ_fb = K_i,v ∫ (ė_q + q̇_c) dt + K_p,v (ė_q + q̇_c)          (7)
    e_q  = q_r − q                                             (8)
    q̇_c  = K_p (e_q + u)                                       (9)

``u`` is the ILC's joint-angle correction (zero without learning). Gains default to Table I of
the paper. All quantities link side: rad, rad/s, rad/s², N·m; arrays of shape ``(n_joints,)``.
The integral is the rectangle rule over the cycle time; ``reset()`` clears it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from hil.nominal import NominalModel

Array = npt.NDArray[np.float64]


def _table_i_kpv() -> tuple[float, ...]:
    return (1440.0, 1440.0, 500.0, 20.0, 14.0, 11.0)


def _table_i_kiv() -> tuple[float, ...]:
    return (1200.0, 2560.0, 1700.0, 104.0, 75.0, 65.0)


@dataclass(frozen=True)
class CascadeGains:
    """K_p (1/s), K_p,v (N·m·s/rad), K_i,v (N·m/rad) per joint; defaults: Table I."""

    kp: tuple[float, ...] = (20.0,) * 6
    kpv: tuple[float, ...] = field(default_factory=_table_i_kpv)
    kiv: tuple[float, ...] = field(default_factory=_table_i_kiv)

    def __post_init__(self) -> None:
        if not len(self.kp) == len(self.kpv) == len(self.kiv):
            raise ValueError("kp, kpv and kiv need one gain per joint each")
        if min(*self.kp, *self.kpv, *self.kiv) < 0:
            raise ValueError("cascade gains must be >= 0")


class ComputedTorque:
    """One controller instance per robot; :meth:`torque` once per cycle."""

    def __init__(self, model: NominalModel, dt: float, gains: CascadeGains | None = None,
                 *, friction_feedforward: bool = True) -> None:
        self.model = model
        self.dt = dt
        self.gains = gains or CascadeGains()
        self._kp = np.asarray(self.gains.kp)
        self._kpv = np.asarray(self.gains.kpv)
        self._kiv = np.asarray(self.gains.kiv)
        self._friction = friction_feedforward
        self._integral = np.zeros(len(self._kp))

    def reset(self) -> None:
        self._integral[:] = 0.0

    def torque(self, q: Array, qd: Array, q_r: Array, qd_r: Array, qdd_r: Array,
               u: Array | None = None) -> Array:
        """τ_c of (4) for measured ``q``, ``qd`` and the reference; ``u`` the ILC input (9)."""
        e = q_r - q
        qd_c = self._kp * (e if u is None else e + u)
        v = (qd_r - qd) + qd_c
        self._integral += v * self.dt
        return self.feedforward(q, qd, qd_r, qdd_r) + self._kiv * self._integral + self._kpv * v

    def feedforward(self, q: Array, qd: Array, qd_r: Array, qdd_r: Array) -> Array:
        """τ_m + τ̃_f of (5)–(6): the torque offset a drive closing (7)–(9) itself is sent."""
        tau = self.model.rnea(q, qd, qdd_r)
        if self._friction:
            tau = tau + self.model.friction_feedforward(qd_r)
        return np.asarray(tau)
