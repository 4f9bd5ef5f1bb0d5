site_name: dtd-runtime
site_description: Dusk Till Dawn (ICRA 2024) night-time stereo depth, packaged for deployment
docs_dir: docs
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

# `mkdocs build --strict` turns every one of these warnings into a failed build:
# a link to a missing page or a missing anchor, and any mkdocstrings reference that does not resolve.
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
  nav:
    omitted_files: warn
    not_found: warn
    absolute_links: warn

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.snippets:
      # benchmarks/README.md and models/README.md are included as pages (one source, rewritten by
      # `python -m benchmarks.report`); a missing file fails the build
      base_path: ["."]
      check_paths: true
  - pymdownx.superfences:
      custom_fences:
        - name: mermaid
          class: mermaid
          format: !!python/name:pymdownx.superfences.fence_code_format

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: ["."]
          options:
            show_root_heading: true
            show_root_full_path: true
            show_source: false
            show_submodules: false
            members_order: source
            filters: ["!^_"]
            docstring_section_style: list
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: true

nav:
  - Home: index.md
  - Model:
      - Model and checkpoints: model.md
      - Stand-in model: standin.md
  - Running depth:
      - dtd-infer: infer.md
      - Calibration formats: calibration.md
      - Library: library.md
      - Fast mode: fast-mode.md
      - Accelerators: accelerators.md
      - ROS: ros.md
      - Many inputs on Ray (dtd-batch): batch.md
  - Evaluation: evaluation.md
  - Training: training.md
  - Export: export.md
  - Errors and reliability: errors.md
  - Benchmarks: benchmarks.md
  - Architecture: architecture.md
  - API reference:
      - reference/index.md
      - reference/dtd_runtime.md
      - reference/stereo.md
      - reference/errors.md
      - reference/geometry.md
      - reference/sgm.md
      - reference/model.md
      - reference/backends.md
      - reference/fast.md
      - reference/calibration.md
      - reference/io.md
      - reference/ros.md
      - reference/stream.md
      - reference/batch.md
      - reference/bench.md
      - reference/evaluation.md
      - reference/cli.md
