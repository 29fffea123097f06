# Seconds to generate: two small environments, three short runs each, one in-session loop.
seed: 0
sensor:
  beams: 32
  columns: 512
environments:
  - name: smoke_town
    style: oldtown
    size_m: [300, 300]
    cross_run:
      runs: 3
      reverse_runs: 1
      route_m: 300
      test_regions: 1
      test_region_m: 100
      train_spacing_m: 15
      test_spacing_m: 15
    insession:
      train_sequences: 0
      test_sequences: 1
      pattern: [new, new, revisit]
      segment_m: 400
      spacing_m: 15
  - name: smoke_river
    style: riverside
    size_m: [600, 300]
    cross_run:
      runs: 3
      reverse_runs: 0
      route_m: 300
      test_regions: 1
      test_region_m: 100
      train_spacing_m: 15
      test_spacing_m: 15
