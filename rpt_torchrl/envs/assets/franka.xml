<!--
  Franka Emika Panda (7-DoF arm + parallel-jaw hand) built from primitive geoms.

  One file, read by MuJoCo (through dm_control's mjcf) and by Pinocchio
  (pin.buildModelFromMJCF), so the simulator and the expert's kinematics agree.
  Kinematics: Franka modified-DH parameters. Limits: Franka's "Limits for Panda".
  Inertials: Gaz et al. 2019 (franka_ros inertial.yaml). Actuation: position servos
  as in MuJoCo Menagerie's panda (general actuators, affine bias).
  Attributes are spelled out on every element (no <default> classes) so that both
  parsers read exactly the same numbers.
-->
<mujoco model="panda">
  <compiler angle="radian" autolimits="true"/>

  <worldbody>
    <body name="link0" gravcomp="1">
      <inertial mass="0.629769" pos="-0.041018 -0.00014 0.049974"
                fullinertia="0.00315 0.00388 0.004285 8.2904e-07 0.00015 8.2299e-06"/>
      <geom name="link0_col" type="capsule" fromto="-0.05 0 0.03 -0.05 0 0.13" size="0.07"
            contype="2" conaffinity="1" rgba="0.95 0.95 0.95 1"/>
      <body name="link1" pos="0 0 0.333" gravcomp="1">
        <inertial mass="4.970684" pos="0.003875 0.002081 -0.04762"
                  fullinertia="0.70337 0.70661 0.0091170 -0.00013900 0.0067720 0.019169"/>
        <joint name="joint1" type="hinge" axis="0 0 1" range="-2.8973 2.8973"
               armature="0.1" damping="1"/>
        <geom name="link1_col" type="capsule" fromto="0 0 -0.25 0 0 -0.05" size="0.06"
              contype="2" conaffinity="1" rgba="0.95 0.95 0.95 1"/>
        <body name="link2" quat="0.70710678 -0.70710678 0 0" gravcomp="1">
          <inertial mass="0.646926" pos="-0.003141 -0.02872 0.003495"
                    fullinertia="0.0079620 0.02811 0.025995 -0.003925 0.010254 0.000704"/>
          <joint name="joint2" type="hinge" axis="0 0 1" range="-1.7628 1.7628"
                 armature="0.1" damping="1"/>
          <geom name="link2_col" type="capsule" fromto="0 0 -0.06 0 0 0.06" size="0.06"
                contype="2" conaffinity="1" rgba="0.95 0.95 0.95 1"/>
          <body name="link3" pos="0 -0.316 0" quat="0.70710678 0.70710678 0 0" gravcomp="1">
            <inertial mass="3.228604" pos="0.027518 0.039252 -0.066502"
                      fullinertia="0.037242 0.036155 0.01083 -0.004761 -0.011396 -0.012805"/>
            <joint name="joint3" type="hinge" axis="0 0 1" range="-2.8973 2.8973"
                   armature="0.1" damping="1"/>
            <geom name="link3_col" type="capsule" fromto="0 0 -0.22 0 0 -0.07" size="0.06"
                  contype="2" conaffinity="1" rgba="0.95 0.95 0.95 1"/>
            <body name="link4" pos="0.0825 0 0" quat="0.70710678 0.70710678 0 0" gravcomp="1">
              <inertial mass="3.587895" pos="-0.05317 0.104419 0.027454"
                        fullinertia="0.025853 0.019552 0.028323 0.007796 -0.001332 0.008641"/>
              <joint name="joint4" type="hinge" axis="0 0 1" range="-3.0718 -0.0698"
                     armature="0.1" damping="1"/>
              <geom name="link4_col" type="capsule" fromto="0 0 -0.06 0 0 0.06" size="0.06"
                    contype="2" conaffinity="1" rgba="0.95 0.95 0.95 1"/>
              <body name="link5" pos="-0.0825 0.384 0" quat="0.70710678 -0.70710678 0 0" gravcomp="1">
                <inertial mass="1.225946" pos="-0.011953 0.041065 -0.038437"
                          fullinertia="0.035549 0.029474 0.008627 -0.002117 -0.004037 0.000229"/>
                <joint name="joint5" type="hinge" axis="0 0 1" range="-2.8973 2.8973"
                       armature="0.1" damping="1"/>
                <geom name="link5_col" type="capsule" fromto="0 0 -0.31 0 0 -0.21" size="0.06"
                      contype="2" conaffinity="1" rgba="0.95 0.95 0.95 1"/>
                <geom name="link5_col2" type="capsule" fromto="0 0.08 -0.2 0 0.08 -0.06" size="0.025"
                      contype="2" conaffinity="1" rgba="0.95 0.95 0.95 1"/>
                <body name="link6" quat="0.70710678 0.70710678 0 0" gravcomp="1">
                  <inertial mass="1.666555" pos="0.060149 -0.014117 -0.010517"
                            fullinertia="0.001964 0.004354 0.005433 0.000109 -0.001158 0.000341"/>
                  <joint name="joint6" type="hinge" axis="0 0 1" range="-0.0175 3.7525"
                         armature="0.1" damping="1"/>
                  <geom name="link6_col" type="capsule" fromto="0 0 -0.07 0 0 0.01" size="0.05"
                        contype="2" conaffinity="1" rgba="0.2 0.2 0.2 1"/>
                  <body name="link7" pos="0.088 0 0" quat="0.70710678 0.70710678 0 0" gravcomp="1">
                    <inertial mass="0.735522" pos="0.010517 -0.004252 0.061597"
                              fullinertia="0.012516 0.010027 0.004815 -0.000428 -0.001196 -0.000741"/>
                    <joint name="joint7" type="hinge" axis="0 0 1" range="-2.8973 2.8973"
                           armature="0.1" damping="1"/>
                    <geom name="link7_col" type="capsule" fromto="0 0 -0.06 0 0 0.08" size="0.04"
                          contype="2" conaffinity="1" rgba="0.95 0.95 0.95 1"/>
                    <body name="hand" pos="0 0 0.107" quat="0.9238795 0 0 -0.3826834" gravcomp="1">
                      <inertial mass="0.73" pos="-0.01 0 0.03" diaginertia="0.001 0.0025 0.0017"/>
                      <!-- Palm box ending at the finger base: the franka_ros capsules push cubes
                           out of the fingers. -->
                      <geom name="palm_col" type="box" size="0.025 0.095 0.029" pos="0 0 0.0294"
                            contype="2" conaffinity="1" rgba="0.95 0.95 0.95 1"/>
                      <site name="tcp" pos="0 0 0.1034" size="0.005" rgba="1 0 0 0"/>
                      <!-- Looks along +z_hand (toward the fingers); camera frames look along -z. -->
                      <camera name="hand_camera" pos="0.06 0 0.02" xyaxes="0 1 0 1 0 0" fovy="75"/>
                      <body name="left_finger" pos="0 0 0.0584" gravcomp="1">
                        <inertial mass="0.015" pos="0 0.007 0.03" diaginertia="2.375e-06 2.375e-06 7.5e-07"/>
                        <joint name="finger_joint1" type="slide" axis="0 1 0" range="0 0.04"
                               armature="0.01" damping="5"/>
                        <geom name="left_pad" type="box" size="0.011 0.007 0.025" pos="0 0.007 0.03"
                              contype="2" conaffinity="1" friction="1.5 0.005 0.0001" condim="4"
                              rgba="0.2 0.2 0.2 1"/>
                      </body>
                      <body name="right_finger" pos="0 0 0.0584" quat="0 0 0 1" gravcomp="1">
                        <inertial mass="0.015" pos="0 0.007 0.03" diaginertia="2.375e-06 2.375e-06 7.5e-07"/>
                        <joint name="finger_joint2" type="slide" axis="0 1 0" range="0 0.04"
                               armature="0.01" damping="5"/>
                        <geom name="right_pad" type="box" size="0.011 0.007 0.025" pos="0 0.007 0.03"
                              contype="2" conaffinity="1" friction="1.5 0.005 0.0001" condim="4"
                              rgba="0.2 0.2 0.2 1"/>
                      </body>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <tendon>
    <!-- Length = finger1 + finger2 = the gripper opening in metres. -->
    <fixed name="gripper_width">
      <joint joint="finger_joint1" coef="1"/>
      <joint joint="finger_joint2" coef="1"/>
    </fixed>
  </tendon>

  <equality>
    <joint name="finger_coupling" joint1="finger_joint1" joint2="finger_joint2"
           solref="0.005 1" solimp="0.95 0.99 0.001"/>
  </equality>

  <actuator>
    <general name="actuator1" joint="joint1" gaintype="fixed" biastype="affine"
             gainprm="4500" biasprm="0 -4500 -450" ctrlrange="-2.8973 2.8973" forcerange="-87 87"/>
    <general name="actuator2" joint="joint2" gaintype="fixed" biastype="affine"
             gainprm="4500" biasprm="0 -4500 -450" ctrlrange="-1.7628 1.7628" forcerange="-87 87"/>
    <general name="actuator3" joint="joint3" gaintype="fixed" biastype="affine"
             gainprm="3500" biasprm="0 -3500 -350" ctrlrange="-2.8973 2.8973" forcerange="-87 87"/>
    <general name="actuator4" joint="joint4" gaintype="fixed" biastype="affine"
             gainprm="3500" biasprm="0 -3500 -350" ctrlrange="-3.0718 -0.0698" forcerange="-87 87"/>
    <general name="actuator5" joint="joint5" gaintype="fixed" biastype="affine"
             gainprm="2000" biasprm="0 -2000 -200" ctrlrange="-2.8973 2.8973" forcerange="-12 12"/>
    <general name="actuator6" joint="joint6" gaintype="fixed" biastype="affine"
             gainprm="2000" biasprm="0 -2000 -200" ctrlrange="-0.0175 3.7525" forcerange="-12 12"/>
    <general name="actuator7" joint="joint7" gaintype="fixed" biastype="affine"
             gainprm="2000" biasprm="0 -2000 -200" ctrlrange="-2.8973 2.8973" forcerange="-12 12"/>
    <!-- Gripper: target opening in metres (0 closed, 0.08 open); 70 N continuous grasp force. -->
    <general name="gripper" tendon="gripper_width" gaintype="fixed" biastype="affine"
             gainprm="1000" biasprm="0 -1000 -60" ctrlrange="0 0.08" forcerange="-70 70"/>
  </actuator>
</mujoco>
