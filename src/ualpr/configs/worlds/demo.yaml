# The demo benchmark's worlds: four environments of distinct character. Train on one, test on
# all (cross-run sets; in-session sequences in the old town and by the river). The in-session
# test loops hold over 300 revisit queries each (about 40% of their queries have no true match),
# enough for the intervals to decide; half of the revisit stretches are driven in reverse.
# Every environment is recorded with the default 64-beam spinning lidar except oldtown_avia: an
# old town like the training one, seen by a narrow-view lidar like the Livox Avia (70 degrees
# wide), a sensor the network never trained on. It has no reverse runs: facing the other way, a
# 70-degree view shares nothing with the place's earlier scans.
# About 5,700 submaps: a few minutes on 2 cores.
seed: 2023
environments:
  - name: oldtown
    style: oldtown
    size_m: [800, 800]
    cross_run: {runs: 5, reverse_runs: 1, route_m: 1400, test_regions: 2, test_region_m: 110,
                train_spacing_m: 6, test_spacing_m: 10}
    insession: {train_sequences: 1, test_sequences: 1, segment_m: 450, spacing_m: 4.5,
                pattern: [new, new, revisit, new, revisit, revisit], reverse_share: 0.5}
  - name: suburb
    style: suburb
    size_m: [900, 900]
    cross_run: {runs: 5, reverse_runs: 1, route_m: 1100, test_regions: 2, test_region_m: 150,
                train_spacing_m: 6, test_spacing_m: 10}
  - name: campus
    style: campus
    size_m: [1000, 1000]
    cross_run: {runs: 5, reverse_runs: 1, route_m: 1100, test_regions: 2, test_region_m: 150,
                train_spacing_m: 6, test_spacing_m: 10}
  - name: riverside
    style: riverside
    size_m: [2000, 450]
    cross_run: {runs: 5, reverse_runs: 1, route_m: 1100, test_regions: 2, test_region_m: 150,
                train_spacing_m: 6, test_spacing_m: 10}
    insession: {train_sequences: 1, test_sequences: 1, segment_m: 450, spacing_m: 6,
                pattern: [new, new, revisit, new, revisit, revisit], reverse_share: 0.5}
  - name: oldtown_avia
    style: oldtown
    size_m: [800, 800]
    sensor: avia
    cross_run: {runs: 5, reverse_runs: 0, route_m: 1100, test_regions: 2, test_region_m: 150,
                train_spacing_m: 40, test_spacing_m: 10}  # sparse training submaps: unused
