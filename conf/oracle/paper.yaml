# Algorithm 1 (resolution-optimal NBV) settings.
defaults:     # the types of these options: nbv/schema.py (Hydra checks them as it composes)
  - /schema/oracle@_here_
  - _self_
gap: 0.005              # metres: correspondence distance for coverage and overlap
s_cov: 0.95             # stop coverage (the paper gives no value; 0.95 gives its 3-9 NBVs, mostly 3-5)
max_iter: 10
thresh_overlap: 0.5     # overlap(z', P_acu) must exceed this
min_keypoints: 3        # ISS keypoints of z' inside the overlap (the paper's NARF >= 3)
reference: observable   # observable | whole: the W_obj that coverage is measured against
leaf: 0.002             # metres: DownsizeFiltering lattice (each point snapped to its cell centre)
overlap: points         # overlap(z', P_acu) counts every point (pixel) of z' (the paper) | cells (one per cell)
explore: 0              # extra rollouts per initial view whose states are labelled by the oracle but
                        # which move on to a random unvisited class with probability
                        # 1 - explore_follow (DAgger-style; 0: Algorithm 1 alone, the paper)
explore_follow: 0.5
explore_s_cov: 1.0      # where exploration rollouts stop (1.0: at max_iter or when no candidate
                        # qualifies, so they also label the states a fixed budget reaches past s_cov)
explore_seed: 0
surface_spacing: 0.0025 # metres: spacing of the dense W_obj surface sample (< voxel size)
iss:                    # Open3D ISS keypoints (replace NARF); radii in metres
  salient_radius: 0.012
  non_max_radius: 0.012
  gamma_21: 0.975
  gamma_32: 0.975
  min_neighbors: 5
teacher: null           # a free lookahead teacher whose value of every candidate each example keeps as
                        # class_value (e.g. lookahead_free_sum: nbv/planning/lookahead.py), for
                        # train.soft_candidates=teacher; null: none (the paper)
