# The documentation site: `pip install -e ".[docs]"`, then `mkdocs serve` (or `mkdocs build --strict`,
# which .ci/run runs: a dead link, a missing page or a broken API reference fails it).
site_name: ragno
site_description: LiDAR-camera region proposals that stay accurate when the LiDAR changes (R-AGNO-RPN) in pure PyTorch
docs_dir: docs
site_dir: site
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - toc.follow

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Use:
      - Training: training.md
      - Evaluation by layers: evaluation.md
      - Predictions and pictures: predictions.md
      - The study and learning studies: study.md
      - Data: data.md
      - Real data and fine-tuning: real-data.md
      - Sweeps and clusters: sweeps.md
      - Speed: speed.md
  - Inside:
      - Architecture: architecture.md
      - Models: models.md
      - Plugins: plugins.md
      - API reference:
          - api/index.md
          - Data structures: api/structures.md
          - Composition: api/compose.md
          - Evaluation: api/evaluation.md
          - Errors: api/errors.md
  - Results:
      - The study: results/README.md
      - Discussion: results/discussion.md
      - Feature reliance: results/feature_reliance.md
      - Learning study: results/learning.md
      - Learning study, discussion: results/learning_discussion.md
      - Real data: results/real.md
      - Simulation to real: results/sim2real.md
      - Second stage: results/two_stage.md

markdown_extensions:
  - tables
  - admonition
  - attr_list
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.inlinehilite

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: google
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false   # "a, b: ..." items document several names at once
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_symbol_type_heading: true
            members_order: source
            filters: ["!^_"]
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: true
            signature_crossrefs: false
            heading_level: 2

# Strict: a dead link or anchor, or a nav entry without its page, fails the build. A page left out of
# the nav (a new report that a command wrote under docs/results/) is only reported: add it to the nav.
validation:
  omitted_files: info
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
