"""The simulated world, shared by the lockstep simulator and the mock autopilot's real-time loop.

Pursuer dynamics (`dynamics`), target trajectories (`scenarios`), the rendered and geometric cameras (`camera`,
`textures`) and the fit of the geometric camera to the rendered one (`fit_camera_model`). Nothing here speaks MAVLink
or knows PX4's rules; `px4_sitl_mock` adds those on top.
"""
