site_name: sensorimotor_jax
site_description: Batched JAX implementation of sensorimotor grounding of the visual field (Laflaquière)
docs_dir: docs
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.arithmatex:
      generic: true
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
              returns_multiple_items: false
            show_source: false
            show_root_heading: false
            show_root_toc_entry: false
            members_order: source
            filters: ["!^_"]
            show_if_no_docstring: false
            heading_level: 2
validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    unrecognized_links: warn
nav:
  - Home: index.md
  - The model: model.md
  - User guide: guide.md
  - Worlds: worlds.md
  - Results:
      - At the paper's scale: reproduction.md
      - The reproduction's table: results.md
      - Grounding beyond the paper: grounding.md
      - Environment complexity: complexity/summary.md
      - Worlds over seeds: worlds/summary.md
  - Estimation:
      - Which detector when: estimation.md
      - The sample-size curve: sample_size/summary.md
  - Scaling:
      - Scaling: scaling.md
      - The scaling study: scaling/scaling.md
  - Performance: performance.md
  - Reliability: reliability.md
  - Module map: modules.md
  - API reference:
      - api/index.md
      - retina: api/retina.md
      - environment: api/environment.md
      - worlds: api/worlds.md
      - images: api/images.md
      - image_worlds: api/image_worlds.md
      - sensor: api/sensor.md
      - kmeans: api/kmeans.md
      - exploration: api/exploration.md
      - counts: api/counts.md
      - count_checks: api/count_checks.md
      - streaming: api/streaming.md
      - counts_store: api/counts_store.md
      - statistics_store: api/statistics_store.md
      - distributed: api/distributed.md
      - information: api/information.md
      - statistics: api/statistics.md
      - search: api/search.md
      - metrics: api/metrics.md
      - features: api/features.md
      - union_find: api/union_find.md
      - map_scores: api/map_scores.md
      - map_structure: api/map_structure.md
      - joint_structure: api/joint_structure.md
      - map_continuity: api/map_continuity.md
      - feature_plots: api/feature_plots.md
      - figure_worker: api/figure_worker.md
      - config: api/config.md
      - run_checks: api/run_checks.md
      - memory: api/memory.md
      - pipeline: api/pipeline.md
      - program_cache: api/program_cache.md
      - run_dir: api/run_dir.md
      - checkpoint: api/checkpoint.md
      - model_file: api/model_file.md
      - npz_reader: api/npz_reader.md
      - plots: api/plots.md
      - aggregate: api/aggregate.md
      - app: api/app.md
