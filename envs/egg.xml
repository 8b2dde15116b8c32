<!-- Egg-stirring scene (template: double-brace fields are filled by envs/scene.py from EnvConfig). -->
<mujoco model="egg_stirring">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{{TIMESTEP}}" solver="{{SOLVER}}" cone="{{CONE}}" iterations="{{ITERATIONS}}"
          ls_iterations="{{LS_ITERATIONS}}" integrator="implicitfast">
    <flag energy="disable"/>
  </option>
  <size memory="48M"/>
  <visual>
    <quality shadowsize="0" offsamples="0" numslices="10" numstacks="6" numquads="1"/>
    <global offwidth="{{OFFW}}" offheight="{{OFFH}}"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.55 0.55 0.55" specular="0.05 0.05 0.05"/>
  </visual>
  <default>
    <default class="pan_collision">
      <geom contype="1" conaffinity="0" group="3" rgba="0.1 0.1 0.1 1" friction="0.5 0.005 0.0001"/>
    </default>
    <default class="pan_wall">
      <geom contype="1" conaffinity="0" rgba="0.12 0.12 0.13 1" friction="0.3 0.005 0.0001"/>
    </default>
    <default class="pan_visual">
      <geom contype="0" conaffinity="0" rgba="0.07 0.07 0.08 1"/>
    </default>
    <default class="arm">
      <geom type="capsule" contype="0" conaffinity="0" rgba="0.85 0.85 0.88 1"/>
      <joint type="hinge" limited="true"/>
    </default>
    <default class="turner">
      <geom type="box" contype="4" conaffinity="3" condim="3" rgba="0.75 0.2 0.1 1"
            friction="0.4 0.005 0.0001" solref="0.01 1"/>
    </default>
    <default class="pslide">
      <joint type="slide" damping="{{PARTICLE_DAMPING}}" armature="0.0002" limited="false"/>
    </default>
    <default class="egg">
      <geom type="sphere" contype="2" conaffinity="3" condim="{{PARTICLE_CONDIM}}"
            friction="{{PARTICLE_FRICTION}} 0.005 0.0001" rgba="{{RAW_RGBA}}" solref="0.02 1"/>
    </default>
    <default class="piece">
      <geom contype="2" conaffinity="3" condim="{{PARTICLE_CONDIM}}"/>
    </default>
  </default>

  <worldbody>
    <light name="top" pos="0.4 0 1.2" dir="0 0 -1" directional="true" diffuse="0.45 0.45 0.45" castshadow="false"/>
    <geom name="table" type="plane" size="1.5 1.5 0.05" pos="0.3 0 0" rgba="0.78 0.74 0.68 1"
          contype="1" conaffinity="0"/>
    <geom name="stove" type="box" size="0.2 0.2 0.002" pos="0.42 0 0.0" rgba="0.2 0.2 0.22 1"
          contype="0" conaffinity="0"/>
    <geom name="torso" type="box" size="0.09 0.14 0.25" pos="-0.26 -0.02 0.28" rgba="0.9 0.9 0.92 1"
          contype="0" conaffinity="0"/>
    <camera name="head" pos="{{CAM_POS}}" xyaxes="{{CAM_XYAXES}}" fovy="{{CAM_FOVY}}"/>
    <body name="pan" pos="{{PAN_POS}}">
      {{PAN_GEOMS}}
    </body>

    <body name="shoulder" pos="{{SHOULDER_POS}}" childclass="arm" gravcomp="1">
      <geom name="shoulder_geom" type="sphere" size="0.05" rgba="0.7 0.7 0.75 1"/>
      <joint name="shoulder_yaw" axis="0 0 1" range="-1.6 1.6" {{DAMP_shoulder_yaw}}/>
      <joint name="shoulder_pitch" axis="0 1 0" range="-0.8 1.7" {{DAMP_shoulder_pitch}}/>
      <body name="upper_arm" gravcomp="1">
        <inertial pos="0.14 0 0" mass="0.9" diaginertia="0.008 0.008 0.001"/>
        <joint name="upper_arm_roll" axis="1 0 0" range="-2.0 2.0" {{DAMP_upper_arm_roll}}/>
        <geom name="upper_arm_geom" fromto="0 0 0 0.28 0 0" size="0.042"/>
        <body name="forearm" pos="0.28 0 0" gravcomp="1">
          <inertial pos="0.12 0 0" mass="0.6" diaginertia="0.004 0.004 0.0006"/>
          <joint name="elbow" axis="0 1 0" range="-0.2 2.6" {{DAMP_elbow}}/>
          <geom name="forearm_geom" fromto="0 0 0 0.26 0 0" size="0.035"/>
          <body name="wrist1" pos="0.26 0 0" gravcomp="1">
            <inertial pos="0 0 0" mass="0.1" diaginertia="0.0001 0.0001 0.0001"/>
            <joint name="forearm_roll" axis="1 0 0" range="-2.2 2.2" {{DAMP_forearm_roll}}/>
            <body name="wrist2" gravcomp="1">
              <inertial pos="0 0 0" mass="0.1" diaginertia="0.0001 0.0001 0.0001"/>
              <joint name="wrist_pitch" axis="0 1 0" range="-1.7 1.7" {{DAMP_wrist_pitch}}/>
              <geom name="wrist_geom" type="sphere" size="0.032" rgba="0.7 0.7 0.75 1"/>
              <body name="hand" gravcomp="1">
                <inertial pos="0.08 0 -0.005" mass="0.35" diaginertia="0.0006 0.0008 0.0006"/>
                <joint name="wrist_yaw" axis="0 0 1" range="-1.3 1.3" {{DAMP_wrist_yaw}}/>
                <geom name="palm" type="box" size="0.045 0.03 0.022" pos="0.05 0 0" rgba="0.3 0.3 0.33 1"/>
                <geom name="fingers" type="box" size="0.02 0.028 0.012" pos="0.075 0 -0.028" rgba="0.3 0.3 0.33 1"/>
                <site name="grip" pos="0.07 0 -0.01" size="0.005" rgba="0 1 0 0"/>
                <site name="tactile_index" type="box" pos="0.09 0.012 -0.026" size="0.006 0.006 0.004" rgba="0 0.6 1 0"/>
                <site name="tactile_middle" type="box" pos="0.075 0.012 -0.026" size="0.006 0.006 0.004" rgba="0 0.6 1 0"/>
                <site name="tactile_ring" type="box" pos="0.06 0.012 -0.026" size="0.006 0.006 0.004" rgba="0 0.6 1 0"/>
                <site name="tactile_palm" type="box" pos="0.075 -0.014 -0.012" size="0.015 0.004 0.008" rgba="0 0.6 1 0"/>
                <geom name="turner_handle" class="turner" size="0.09 0.011 0.005" pos="0.14 0 -0.012"/>
                <geom name="turner_blade" class="turner" size="0.042 0.036 0.0015" pos="0.2664 0 -0.033"
                      euler="0 0.5236 0"/>
                <site name="turner_tip" pos="0.3027 0 -0.054" euler="0 0.5236 0" size="0.004" rgba="1 0 0 0"/>
                <site name="turner_blade_centre" pos="0.2664 0 -0.033" euler="0 0.5236 0" size="0.004" rgba="1 0 0 0"/>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>

    {{PARTICLES}}
  </worldbody>

  <equality>
    {{BONDS}}
  </equality>

  <actuator>
    {{ACTUATORS}}
  </actuator>
</mujoco>
