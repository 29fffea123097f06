# The generalist's worlds: the demo's seven test sets, byte for byte (same seed, same
# environments), plus six training worlds of every style, each recorded by another lidar
# (16 / 32 / 64 / 128-beam spinning ones and a 70-degree Livox-like view), pooled into one
# training set `generalist` (domain randomisation; `configs/train/minkloc3d_generalist.yaml`
# adds full-yaw rotation). None of the test worlds is trained on, so every test set is novel.
# About 11,000 submaps: 3-5 minutes on 2 cores.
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
  # ---- training worlds of the generalist (test regions small and sparse: unused)
  - name: gen_oldtown
    style: oldtown
    size_m: [800, 800]
    sensor: os1-64
    cross_run: {runs: 5, reverse_runs: 1, route_m: 1100, test_regions: 1, test_region_m: 60,
                train_spacing_m: 6, test_spacing_m: 30}
    insession: {train_sequences: 1, test_sequences: 1, segment_m: 400, spacing_m: 5,
                pattern: [new, new, revisit, new, revisit], reverse_share: 0.5}
  - name: gen_suburb
    style: suburb
    size_m: [900, 900]
    sensor: vlp16
    cross_run: {runs: 5, reverse_runs: 1, route_m: 1100, test_regions: 1, test_region_m: 60,
                train_spacing_m: 6, test_spacing_m: 30}
  - name: gen_campus
    style: campus
    size_m: [1000, 1000]
    sensor: hdl32
    cross_run: {runs: 5, reverse_runs: 1, route_m: 1100, test_regions: 1, test_region_m: 60,
                train_spacing_m: 6, test_spacing_m: 30}
    insession: {train_sequences: 1, test_sequences: 1, segment_m: 400, spacing_m: 5,
                pattern: [new, new, revisit, new, revisit], reverse_share: 0.5}
  - name: gen_riverside
    style: riverside
    size_m: [2000, 450]
    sensor: os1-128
    cross_run: {runs: 5, reverse_runs: 1, route_m: 1100, test_regions: 1, test_region_m: 60,
                train_spacing_m: 6, test_spacing_m: 30}
  - name: gen_oldtown_avia
    style: oldtown
    size_m: [800, 800]
    sensor: avia
    cross_run: {runs: 5, reverse_runs: 0, route_m: 1100, test_regions: 1, test_region_m: 60,
                train_spacing_m: 6, test_spacing_m: 30}
  - name: gen_campus_avia
    style: campus
    size_m: [1000, 1000]
    sensor: avia
    cross_run: {runs: 5, reverse_runs: 0, route_m: 1100, test_regions: 1, test_region_m: 60,
                train_spacing_m: 6, test_spacing_m: 30}
training_mixes:
  generalist: [gen_oldtown, gen_oldtown_insession, gen_suburb, gen_campus, gen_campus_insession,
               gen_riverside, gen_oldtown_avia, gen_campus_avia]
