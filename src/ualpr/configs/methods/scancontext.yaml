description: >
  Scan Context (Kim and Kim, IROS 2018): the handcrafted baseline; nothing to train
  (docs/methods.md, "Scan Context").
method: scancontext
options:
  rings: 20          # polar rings out to max_radius
  sectors: 60        # 6-degree sectors; the column shifts searched over
  max_radius: 1.0    # benchmark submaps are on the [-1, 1] scale
  candidates: 25     # ring-key preselection per query; 0 compares every entry
  batch_size: 64
