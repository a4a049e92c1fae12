"""SynthNight: a procedural night/day street benchmark rendered on the CPU with numpy.

Real night datasets cannot be downloaded in this project, so it renders its own: per
sequence a street (a constant-curvature arc), seen by a forward-driving car camera 1.5 m
above the road, by day and by night, with exact ground truth.

Modules:

* :mod:`.world` - road geometry and road coordinates (s, l), the street layout generator
  (facades with windows, parked and moving cars, lamp posts, trees, bollards, signs), the
  ego trajectory and the building skyline used for sun shadows.
* :mod:`.raycast` - analytic ray casting of ground, yaw-oriented boxes, vertical cylinders
  and spheres, with screen-space and occlusion culling.
* :mod:`.textures` - band-limited procedural patterns attached to surface coordinates.
* :mod:`.shading` - albedo, emitters, day (sun, sky, shadows) and night (lamps, headlights,
  lit windows, wet-road glint) lighting.
* :mod:`.camera` - pinhole intrinsics, and the sensor: lens blur, glare halos, veiling glare,
  Poisson-Gaussian noise (variance a * signal + b), gamma, 8-bit rounding.
* :mod:`.looks` - the day look and the ``nuscenes`` / ``robotcar`` night looks.
* :mod:`.lidar` - a 32-beam spinning LiDAR projected into the camera.
* :mod:`.render` - one frame: G-buffer, shading, splatted point emitters, night motion blur
  (the shutter integrated along the ego motion), sensor, GT.
* :mod:`.sequence` - one sequence written to disk in the dataset schema.

Ground-truth conventions (as written by ``stages.dag.generate``):

* ``depth``: camera-frame z in metres, float32; **0 where unknown**: sky pixels (rays that
  meet nothing) and surfaces beyond ``max_depth_m`` (250 m by default). Evaluation treats 0
  as invalid.
* ``lidar``: sparse depth from the LiDAR (0 = no return), only points the camera also sees.
* ``regions``: from the noise-free display image with the project's luminance thresholds
  (:mod:`stages.imaging`: luma < 0.05 under-exposed (1), > 0.90 over-exposed (2)).
* ``moving``: 1 on the independently moving cars.
* ``poses.txt``: camera-to-world; world x right, y forward, z up at the start of the road.
* ``day_rgb`` (night_train, night_val, night_test): the same frame (scene, pose, moving cars) lit by day.

Everything is deterministic: a sequence's world and every frame's noise come from generators
seeded by (dataset seed, split, sequence index[, frame]).
"""
