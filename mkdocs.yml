site_name: cbfrl
site_description: Safe reinforcement learning by statewise projection with control barrier functions
repo_url: https://github.com/cbfrl/cbfrl
docs_dir: docs
site_dir: build/site
strict: true
nav:
  - Home: index.md
  - Writing a barrier: barriers.md
  - API reference:
      - cbfrl: api/cbfrl.md
      - Barriers and CBF rows: api/barriers.md
      - Projection: api/projection.md
      - Safety filter: api/wrappers.md
      - Tasks: api/tasks.md
      - Training and runs: api/runs.md
      - Policies and evaluation: api/policies.md
      - Algorithm configs: api/configs.md
      - Policy steps: api/safety.md
  - Reproduction: reproduction.md
  - Benchmarks: benchmarks.md
  - Design notes: design.md
  - Measurements: measurements.md
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            members_order: source
            filters: ["!^_"]
            merge_init_into_class: true
