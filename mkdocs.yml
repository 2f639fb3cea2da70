site_name: granular
site_description: Stress-controlled jamming of soft frictionless spheres and convex polyhedra
docs_dir: docs
strict: true
theme:
  name: mkdocs

# docs/gen_spec.py is also a hook: it regenerates the spec guide (docs/spec.md)
# from granular.spec.run_spec_schema() at build time, so the site never drifts.
hooks:
  - docs/gen_spec.py

exclude_docs: |
  gen_spec.py
  gen_results.py
  hooks/
  *.jsonl

markdown_extensions:
  - toc:
      permalink: true
  - attr_list
  - admonition
  - tables
  - fenced_code

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          options:
            docstring_style: numpy
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_signature_annotations: false
            members_order: source
            filters: ["!^_"]
            heading_level: 3
            merge_init_into_class: true

nav:
  - Home: index.md
  - Quickstart: quickstart.md
  - Architecture: architecture.md
  - Tutorial: tutorial.md
  - The run spec: spec.md
  - Physics: physics.md
  - Mechanics of jammed packings: mechanics.md
  - Write your own shape or plugin: plugins.md
  - HDF5 run file: hdf5.md
  - Export and rendering: export.md
  - Sweeps: sweeps.md
  - Results:
      - The paper's ensembles (sweeps): results.md
      - Error against run time: error_vs_time.md
      - Numerical stability: stability.md
      - Broad and narrow phase: neighbours_and_narrow_phase.md
  - Performance: performance.md
  - API reference: api.md
