# Geometric verification of loop-closure candidates (docs/localization.md, "Verified loop
# closure"): the one configuration every committed verified result uses, on every recording.
# Chosen on the development pair (../shared/real/hku_pair) and confirmed on generated
# recordings it was not tuned on.
level: true               # level each scan with gravity (roll / pitch) where it is known
min_range_m: 0.5
max_range_m: 40.0
max_points: 20000         # a dense scan is thinned (evenly) to this many points first
max_fine_points: 1500     # and to this many voxels at each resolution (memory: ~225 bytes a
max_coarse_points: 750    # voxel per map entry; the time of a registration grows with them)
# global initial guess: phase correlation of bird's-eye-view images over yaw and shift
bev_cell_m: 0.5
bev_size: 96
bev_ground_clear_m: 1.2   # the image holds points this far above the scan's ground level
bev_max_points: 6000
bev_whiten: 0.5
yaw_span_deg: 45.0        # around each candidate's suggested yaw (0 when it suggests none)
yaw_step_deg: 5.0
max_shift_m: 12.0
# VGICP (small_gicp), coarse then fine
coarse_voxel_m: 1.0
coarse_corr_m: 2.0
coarse_iters: 10
fine_voxel_m: 0.5
fine_corr_m: 1.0
fine_iters: 15
neighbors: 10
# evidence
overlap_m: 0.5            # a point overlaps when an aligned point of the other scan is this close
overlap_points: 400       # overlap measured on this many evenly strided points each way
# candidates: besides the method's, the time neighbours of its first few
neighbours_of_top: 3
neighbour_span: 2
