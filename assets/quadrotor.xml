<!-- Crazyflie 2.x (CF2X) quadrotor for reforma_jax.
     Dynamics: one free body; rotor thrust/torque are NOT MuJoCo actuators -- reforma_jax computes the
     per-motor wrench from RPMs (SPEC §2) and writes it to xfrc_applied, so arm length, mass and inertia can
     be randomized per env. Contacts are disabled; the floor and the gate are geometry for rendering and for
     the task's geometric collision checks (reforma_jax/tasks reads the gate from the named geoms/site below). -->
<mujoco model="cf2x">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.004166666666666667" integrator="Euler" gravity="0 0 -9.8">
    <flag contact="disable" constraint="disable" eulerdamp="disable"/>
  </option>
  <default>
    <!-- no geom takes part in collision detection (MJX contacts off; collisions are checked geometrically) -->
    <geom contype="0" conaffinity="0" density="0"/>
  </default>
  <visual>
    <global offwidth="640" offheight="480"/>
    <headlight ambient="0.4 0.4 0.4" diffuse="0.6 0.6 0.6"/>
  </visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.85 0.85 0.85" rgb2="0.7 0.7 0.7" width="512" height="512"/>
    <material name="grid" texture="grid" texrepeat="8 8" reflectance="0.05"/>
    <material name="frame" rgba="0.9 0.45 0.1 1"/>
  </asset>
  <worldbody>
    <light pos="0 0 4" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="3 3 0.05" material="grid"/>
    <!-- Gate of the fly-through-gate task (SPEC §5): plane y = -0.5, opening |x| <= 0.2, 0.15 <= z <= 0.45,
         frame 0.05 m thick (y) and 0.05 m wide. The opening is the site "gate_opening" (half sizes). -->
    <body name="gate" pos="0 -0.5 0">
      <site name="gate_opening" type="box" pos="0 0 0.3" size="0.2 0.025 0.15" rgba="0 0 0 0"/>
      <geom name="gate_left" type="box" pos="-0.225 0 0.3" size="0.025 0.025 0.175" material="frame"/>
      <geom name="gate_right" type="box" pos="0.225 0 0.3" size="0.025 0.025 0.175" material="frame"/>
      <geom name="gate_top" type="box" pos="0 0 0.475" size="0.25 0.025 0.025" material="frame"/>
      <geom name="gate_bottom" type="box" pos="0 0 0.125" size="0.25 0.025 0.025" material="frame"/>
      <geom name="gate_stand_left" type="box" pos="-0.225 0 0.05" size="0.01 0.01 0.05" material="frame"/>
      <geom name="gate_stand_right" type="box" pos="0.225 0 0.05" size="0.01 0.01 0.05" material="frame"/>
    </body>
    <site name="target" type="sphere" pos="0 0 1" size="0.02" rgba="0.1 0.8 0.1 0.6"/>
    <body name="drone" pos="0 0 1">
      <freejoint name="root"/>
      <!-- CF2X: mass 0.027 kg, inertia diag(1.4e-5, 1.4e-5, 2.17e-5) kg m^2 (gym-pybullet-drones cf2x.urdf). -->
      <inertial pos="0 0 0" mass="0.027" diaginertia="1.4e-5 1.4e-5 2.17e-5"/>
      <geom name="body" type="box" size="0.015 0.015 0.006" rgba="0.2 0.2 0.2 1" mass="0"/>
      <geom name="arm02" type="capsule" fromto="0.028 -0.028 0 -0.028 0.028 0" size="0.003" rgba="0.3 0.3 0.3 1" mass="0"/>
      <geom name="arm13" type="capsule" fromto="-0.028 -0.028 0 0.028 0.028 0" size="0.003" rgba="0.3 0.3 0.3 1" mass="0"/>
      <!-- rotors in gym-pybullet-drones main order: p0 (+,-), p1 (-,-), p2 (-,+), p3 (+,+) -->
      <geom name="rotor0" type="cylinder" pos="0.028 -0.028 0.006" size="0.023 0.001" rgba="0.8 0.1 0.1 0.6" mass="0"/>
      <geom name="rotor1" type="cylinder" pos="-0.028 -0.028 0.006" size="0.023 0.001" rgba="0.1 0.1 0.8 0.6" mass="0"/>
      <geom name="rotor2" type="cylinder" pos="-0.028 0.028 0.006" size="0.023 0.001" rgba="0.1 0.1 0.8 0.6" mass="0"/>
      <geom name="rotor3" type="cylinder" pos="0.028 0.028 0.006" size="0.023 0.001" rgba="0.8 0.1 0.1 0.6" mass="0"/>
    </body>
  </worldbody>
</mujoco>
