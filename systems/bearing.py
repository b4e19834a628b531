"""Bearings between agents and their rates (SPEC 1), and the BearingSensor.

A bearing g_ij (agent i sees agent j) is the unit vector from p_i to p_j
expressed in agent i's heading frame Rz(heading_i):

    g_ij = Rz(psi_i)^T (p_j - p_i) / ||p_j - p_i||                (Eq. D.8)

and its rate, with P_ij = I - g_ij g_ij^T, d_ij = ||p_j - p_i||, S = [e_z]x:

    g_ij' = P_ij Rz(psi_i)^T (v_j - v_i) / d_ij - psi_i' S g_ij
"""

import math
import warnings

import numpy as np
from pydrake.systems.framework import LeafSystem_
from pydrake.systems.scalar_conversion import TemplateSystem

from bearing_formation.systems.rigidity import projection

S_Z = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])


def rotation_z(angle):
    """Rz(angle) for a scalar of any Drake type."""
    c, s = np.cos(angle), np.sin(angle)
    zero = 0.0 * c
    return np.array([[c, -s, zero], [s, c, zero], [zero, zero, zero + 1.0]])


def bearing(p_i, heading_i, p_j):
    """g_ij in agent i's heading frame (3-vector)."""
    e = np.asarray(p_j) - np.asarray(p_i)
    distance = np.sqrt(e @ e)
    return rotation_z(heading_i).T @ e / distance


def bearing_rate(p_i, heading_i, v_i, heading_rate_i, p_j, v_j):
    """g_ij' for world velocities v_i, v_j and heading rate of agent i."""
    e = np.asarray(p_j) - np.asarray(p_i)
    distance = np.sqrt(e @ e)
    R_T = rotation_z(heading_i).T
    g = R_T @ e / distance
    return projection(g) @ R_T @ (np.asarray(v_j) - np.asarray(v_i)) \
        / distance - heading_rate_i * (S_Z @ g)


def normalized_desired_bearing(g, name="desired bearing", warn=True):
    """Returns g / ||g||; raises on a non-finite or zero g and warns when g
    was not a unit vector (the thesis' (0.6, 0.6, 0.52) has norm 0.995)."""
    g = np.asarray(g, dtype=float)
    if g.shape != (3,) or not np.all(np.isfinite(g)):
        raise ValueError(f"{name} must be 3 finite numbers, got {g.tolist()!r}")
    norm = np.linalg.norm(g)
    if norm < 1e-9:
        raise ValueError(f"{name} must be nonzero, got {g.tolist()!r}")
    if warn and abs(norm - 1.0) > 1e-6:
        warnings.warn(f"{name} {g.tolist()!r} has norm {norm:.6g}; "
                      "normalising it", stacklevel=2)
    return g / norm


@TemplateSystem.define("BearingSensor_")
def BearingSensor_(T):

    class Impl(LeafSystem_[T]):
        """Unit bearings from an observer to each of its neighbours.

        .. pydrake_system::

            name: BearingSensor
            input_ports:
            - observer_pose
            - neighbor_pose_0
            - ...
            - neighbor_pose_{m-1}
            - noise (optional)
            output_ports:
            - bearings

        Poses are ``[x, y, z, heading]``. ``bearings`` stacks the m unit
        vectors g_0j (3 each) in the observer's heading frame (SPEC 1). The
        optional ``noise`` (3 m) is added before each bearing is normalised
        again. When the observer comes closer than ``min_distance`` to a
        neighbour the sensor raises a RuntimeError naming both and the time,
        instead of emitting NaN. Supports double (scalar math), AutoDiffXd
        and Expression (numpy; the distance check is for double only).
        """

        def _construct(self, observer="observer", neighbors=("neighbor",),
                       min_distance=1e-3, converter=None):
            LeafSystem_[T].__init__(self, converter)
            if not neighbors:
                raise ValueError("neighbors must name at least one agent")
            if not min_distance > 0:
                raise ValueError(
                    f"min_distance must be positive, got {min_distance!r}")
            self.observer = observer
            self.neighbors = tuple(neighbors)
            self.min_distance = float(min_distance)
            # Ports kept: get_input_port costs 2 us.
            self._observer = self.DeclareVectorInputPort("observer_pose", 4)
            self._neighbor_ports = [
                self.DeclareVectorInputPort(f"neighbor_pose_{k}", 4)
                for k in range(len(self.neighbors))]
            self._noise = self.DeclareVectorInputPort(
                "noise", 3 * len(self.neighbors))
            self.DeclareVectorOutputPort(
                "bearings", 3 * len(self.neighbors), self._calc_bearings,
                prerequisites_of_calc={self.all_input_ports_ticket()})

        def _construct_copy(self, other, converter=None):
            Impl._construct(self, other.observer, other.neighbors,
                            other.min_distance, converter=converter)

        def _calc_bearings(self, context, output):
            observer = self._observer.Eval(context)
            noise = None
            if self._noise.HasValue(context):
                noise = self._noise.Eval(context)
            if T is float:
                output.SetFromVector(self._float_bearings(
                    context, observer.tolist(), noise))
                return
            R_T = rotation_z(observer[3]).T
            values = []
            for k, port in enumerate(self._neighbor_ports):
                e = port.Eval(context)[:3] - observer[:3]
                g = R_T @ e / np.sqrt(e @ e)
                if noise is not None:
                    g = g + noise[3 * k:3 * k + 3]
                    g = g / np.sqrt(g @ g)
                values.append(g)
            output.SetFromVector(np.concatenate(values))

        def _float_bearings(self, context, observer, noise):
            """The float path in scalars (math: a fifth of numpy's cost)."""
            x, y, z, heading = observer
            c, s = math.cos(heading), math.sin(heading)
            values = []
            for k, port in enumerate(self._neighbor_ports):
                nx, ny, nz, _ = port.Eval(context).tolist()
                ex, ey, ez = nx - x, ny - y, nz - z
                distance = math.sqrt(ex * ex + ey * ey + ez * ez)
                if distance < self.min_distance:
                    raise RuntimeError(
                        f"{self.observer} and {self.neighbors[k]} are "
                        f"{distance:.3g} m apart at t = "
                        f"{context.get_time():.4f} s (below "
                        f"{self.min_distance:g} m): their bearing is "
                        "undefined")
                # Rz(heading)^T e / d
                g = [(c * ex + s * ey) / distance,
                     (-s * ex + c * ey) / distance, ez / distance]
                if noise is not None:
                    g = [gi + ni for gi, ni in
                         zip(g, noise[3 * k:3 * k + 3].tolist())]
                    norm = math.sqrt(g[0] ** 2 + g[1] ** 2 + g[2] ** 2)
                    g = [gi / norm for gi in g]
                values += g
            return values

    return Impl


BearingSensor = BearingSensor_[None]
