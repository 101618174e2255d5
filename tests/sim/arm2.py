"""A throwaway planar 2-link arm (MJCF) and a robot stub for the sim tests."""

from __future__ import annotations

import mujoco
import numpy as np
import torch

ARM2_XML = """
<mujoco model="arm2">
  <option timestep="{dt}" integrator="{integrator}"/>
  <default>
    <joint type="hinge" axis="0 1 0" armature="0.01"/>
    <geom type="capsule" size="0.03" contype="0" conaffinity="0"/>
  </default>
  <worldbody>
    <body name="l1" pos="0 0 0.5">
      <joint name="j1"/>
      <geom fromto="0 0 0 0.4 0 0" mass="1.0"/>
      <body name="l2" pos="0.4 0 0">
        <joint name="j2"/>
        <geom fromto="0 0 0 0.3 0 0" mass="0.6"/>
        <site name="tip" pos="0.3 0 0"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor joint="j1" {limits1}/>
    <motor joint="j2" {limits2}/>
  </actuator>
</mujoco>
"""


def arm2_model(
    *, dt=0.002, integrator="Euler", limits=("ctrlrange='-20 20'", "ctrlrange='-5 5'")
) -> mujoco.MjModel:
    xml = ARM2_XML.format(
        dt=dt, integrator=integrator, limits1=limits[0], limits2=limits[1]
    )
    return mujoco.MjModel.from_xml_string(xml.replace("'", '"'))


class Arm2:
    """Minimal robot stub: ``model``, ``ee_site``, ``nq``, and M / bias from MuJoCo."""

    nq = 2

    def __init__(
        self, model: mujoco.MjModel | None = None, ee_site: str | None = "tip"
    ):
        self.model = arm2_model() if model is None else model
        self.ee_site = ee_site
        self._data = mujoco.MjData(self.model)

    def _eval(self, q, qd, what):
        qf = q.detach().reshape(-1, self.nq).numpy()
        qdf = qd.detach().reshape(-1, self.nq).numpy()
        out = []
        for qi, qdi in zip(qf, qdf, strict=True):
            d = self._data
            d.qpos[:], d.qvel[:] = qi, qdi
            mujoco.mj_forward(self.model, d)
            if what == "M":
                M = np.zeros((self.nq, self.nq))
                mujoco.mj_fullM(self.model, d, M)
                out.append(M)
            else:
                out.append(d.qfrc_bias.copy())
        arr = torch.as_tensor(np.array(out), dtype=q.dtype)
        return arr.reshape(q.shape[:-1] + arr.shape[1:])

    def mass_matrix(self, q):
        return self._eval(q, torch.zeros_like(q), "M")

    def bias(self, q, qd):
        return self._eval(q, qd, "bias")
