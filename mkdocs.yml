site_name: replan-torch
site_description: Learning replanning policies (DMPs replanned on the fly) with contextual MORE, in TorchRL style
docs_dir: docs
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
  palette:
    scheme: default
    primary: indigo
hooks:
  - docs/hooks.py  # builds the API's source tree: envs/, trainers/, pages/ inside replan_torch/, as installed
exclude_docs: |
  hooks.py
markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.details
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [build/api-source]
          options:
            docstring_style: google
            # The docstrings name related parameters together ("kp, kd: the gains"): read as written.
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
            show_root_heading: true
            show_root_full_path: true
            show_source: false
            members_order: source
            separate_signature: true
            show_signature_annotations: true
            heading_level: 2
            filters: ["!^_"]
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Tutorials:
      - The MORE loop: tutorials/more-loop.md
      - Replanning on your own TorchRL env: tutorials/your-torchrl-env.md
      - Your own task in the trainer: tutorials/your-task.md
      - Context features and encoders: tutorials/neural-context.md
      - From simulation to a robot: tutorials/to-a-robot.md
      - MORE as a black-box optimiser: tutorials/black-box.md
  - Design:
      - How data flows: design/data-flow.md
      - The task registry: design/tasks.md
      - Layout, runs and pages: design/layout.md
  - Theory:
      - Contextual MORE and its options: theory/more.md
  - API reference:
      - Overview: api/index.md
      - replan_torch: api/core.md
      - replan_torch.robots: api/robots.md
      - replan_torch.tasks and options: api/tasks.md
      - replan_torch.envs: api/envs.md
      - replan_torch.trainers: api/trainers.md
      - replan_torch.pages: api/pages.md
  - Results:
      - Overview: results/index.md
      - Hole reaching: results/hole_reaching.md
      - Hole reaching, MORE's options: results/hole_reaching_options.md
      - Table tennis: results/table_tennis.md
      - Table tennis, the ball filter: results/table_tennis_filter.md
      - Table tennis, one plan made later: results/table_tennis_plan_time.md
      - Table tennis, MORE's options: results/table_tennis_options.md
      - Ball catching: results/ball_catching.md
      - Safe replanning: results/safe_replanning.md
      - Context features: results/neural_context.md
      - Gymnasium arms: results/gymnasium.md
      - dm_control's reacher: results/dm_control_reacher.md
      - BBOB: results/bbob.md
      - CAS-MORE against its authors' code: results/cas_more_reference.md
      - Contextual benchmarks: results/contextual.md
      - Baselines (deep RL, CMA-ES): results/baselines.md
      - Speed: results/speed.md
  - Changelog: changelog.md
