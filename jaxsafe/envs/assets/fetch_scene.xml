<!--
  jaxsafe Fetch scene, built for MJX speed (see jaxsafe/envs/fetch.py for the rationale).

  The full Fetch arm is replaced by its end effector: the closed fingers merged into one box
  on a body with three world-aligned slide joints and gravity compensation, welded to the
  mocap body "robot0:mocap" with Fetch's weld solref/solimp. All geoms have
  contype = conaffinity = 0; contacts come only from the explicit <pair>s below, and the task
  files add the object and barrier pairs.

  Mocap bodies, in this order: robot0:mocap (the arm's target), target0 (goal marker),
  and in the barrier task barrier0 (the barrier is static per episode but re-placed at reset).

  This file is a template: {OBJECT}, {BARRIER}, {PAIRS} and {FINGER} (the finger pairs' condim
  and friction, FetchConfig.finger_condim) are filled in by jaxsafe.envs.fetch.
-->
<mujoco model="jaxsafe_fetch">
  <compiler angle="radian" coordinate="local"/>
  <option timestep="0.002" iterations="4" ls_iterations="4" solver="Newton">
    <flag warmstart="enable"/>
  </option>
  <size nconmax="0" njmax="0"/>
  <visual>
    <global offwidth="480" offheight="480"/>
    <headlight ambient="0.2 0.2 0.2" diffuse="0.4 0.4 0.4" specular="0.1 0.1 0.1"/>
  </visual>
  <asset>
    <texture name="skybox" type="skybox" builtin="gradient" rgb1="0.44 0.85 0.56" rgb2="0.46 0.87 0.58" width="32" height="32"/>
    <material name="floor_mat" rgba="0.2 0.2 0.2 1" specular="0" shininess="0"/>
    <material name="table_mat" rgba="0.93 0.93 0.93 1" specular="0" shininess="0.5"/>
    <material name="gripper_mat" rgba="0.356 0.361 0.376 1" specular="0.5" shininess="0.3"/>
    <material name="object_mat" rgba="0.35 0.35 0.35 1" specular="0.2" shininess="0.2"/>
    <material name="barrier_mat" rgba="1 1 0 1" specular="0.2" shininess="0.2"/>
    <material name="target_mat" rgba="1 0 0 1"/>
  </asset>
  <default>
    <geom contype="0" conaffinity="0" margin="0" condim="3"/>
  </default>
  <worldbody>
    <light name="top" directional="true" ambient="0.2 0.2 0.2" diffuse="0.8 0.8 0.8" specular="0.3 0.3 0.3" castshadow="false" pos="0 0 4" dir="0 0 -1"/>
    <geom name="floor0" type="plane" pos="0.8 0.75 0" size="0.85 0.7 1" material="floor_mat"/>
    <body name="table0" pos="1.3 0.75 0.2">
      <geom name="table0" type="box" size="0.25 0.35 0.2" mass="2000" material="table_mat"/>
    </body>
    <body name="robot0:mocap" mocap="true" pos="1.3418 0.7491 0.5547"/>
    <body name="target0" mocap="true" pos="1.3418 0.7491 0.5347">
      <site name="target0" type="sphere" size="0.02" rgba="1 0 0 1"/>
    </body>
    <body name="robot0:gripper_link" pos="1.3418 0.7491 0.5547" gravcomp="1">
      <joint name="robot0:slide_x" type="slide" axis="1 0 0" damping="0" armature="0"/>
      <joint name="robot0:slide_y" type="slide" axis="0 1 0" damping="0" armature="0"/>
      <joint name="robot0:slide_z" type="slide" axis="0 0 1" damping="0" armature="0"/>
      <inertial pos="0 0 0" mass="1.5" diaginertia="0.005 0.005 0.005"/>
      <geom name="robot0:fingers" type="box" pos="0 0 0.0025" size="0.0135 0.0149 0.0385" material="gripper_mat"/>
      <site name="robot0:grip" pos="0 0 -0.02" size="0.02" rgba="1 0 0 0"/>
    </body>
{OBJECT}{BARRIER}  </worldbody>
  <equality>
    <weld name="mocap_weld" body1="robot0:mocap" body2="robot0:gripper_link" solimp="0.9 0.95 0.001" solref="0.02 1"/>
  </equality>
  <contact>
    <pair name="gripper_table" geom1="robot0:fingers" geom2="table0" {FINGER}/>
{PAIRS}  </contact>
</mujoco>
