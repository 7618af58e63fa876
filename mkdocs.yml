site_name: compose-jax
site_description: ComPose (CVPR 2026) in JAX/Flax NNX — category-level 6-D object pose and size with in-network shape completion
docs_dir: docs
repo_name: compose-jax
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
markdown_extensions:
  - tables
  - admonition
  - attr_list
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          options:
            docstring_style: google
            show_source: false
            show_root_heading: false
            show_submodules: false
            members_order: source
            filters: ["!^_"]
            heading_level: 2
            # The house style documents shapes and meanings in the docstrings and leaves types
            # to the signatures; many host-side functions take untyped numpy / dict arguments,
            # so a missing annotation is not a docstring defect. Every other griffe warning fails.
            docstring_options:
              warn_missing_types: false
validation:
  nav:
    omitted_files: info
    not_found: warn
  links:
    not_found: warn
    absolute_links: info
    unrecognized_links: info
    anchors: info
nav:
  - Home: index.md
  - Usage: usage.md
  - Exported weights: pretrained.md
  - Results: results.md
  - The paper's tables: paper_tables.md
  - Guides:
      - Training: training.md
      - Data: data.md
      - Your own meshes: meshes.md
      - Evaluation: evaluation.md
      - NOCS evaluation semantics: nocs_eval.md
      - Geometric ops: ops.md
      - Performance: performance.md
      - The comparison of Fig. 2 / Tab. 4: compare.md
      - Reliability: reliability.md
  - Design:
      - Architecture and design notes: architecture.md
      - DINOv2: dinov2.md
      - AG-Pose: agpose.md
      - The NOCS frame: nocs_frame.md
      - JAX idioms: jax_idioms.md
      - Contracts: CONTRACTS.md
      - Layout and development: development.md
      - Profiles:
          - Before (depth128, B = 24): profiles/before_depth128_b24.md
          - After (depth128, B = 24): profiles/after_depth128_b24.md
          - DINOv2 RGB-D (B = 24): profiles/dinov2_rgbd256_b24.md
  - API reference:
      - compose_jax.ops: api/ops.md
      - compose_jax.losses: api/losses.md
      - compose_jax.models: api/models.md
      - compose_jax.data: api/data.md
      - compose_jax.train: api/train.md
      - compose_jax.evaluators: api/evaluators.md
      - compose_jax.inference: api/inference.md
      - compose_jax.cli: api/cli.md
      - compose_jax.compare: api/compare.md
