# The demo benchmark's worlds: four environments of distinct character. Train on one, test on
# all (cross-run sets; in-session sequences in the old town and by the river). The in-session
# test loops hold over 300 revisit queries each (about 40% of their queries have no true match),
# enough for the intervals to decide; half of the revisit stretches are driven in reverse.
# About 5,000 submaps with the default 64-beam sensor: a few minutes on 2 cores.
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
