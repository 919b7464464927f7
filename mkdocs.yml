site_name: jaxsam
site_description: Collaborative smoothing and mapping, vertical EKF and traversability grids for teams of ground vehicles, in JAX
docs_dir: docs
site_dir: site
strict: true
nav:
  - Home: index.md
  - The model: model.md
  - The solver: solver.md
  - Adding a factor: adding-a-factor.md
  - Command line: cli.md
  - API reference:
      - horizontal: api/horizontal.md
      - vertical: api/vertical.md
      - grids: api/grids.md
      - simulation: api/simulation.md
      - montecarlo: api/montecarlo.md
      - tuning: api/tuning.md
      - association: api/association.md
      - io: api/io.md
      - plotting, log, geometry: api/plotting.md
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            docstring_options:
              warn_missing_types: false
              warn_unknown_params: false
            show_source: false
            members_order: source
            show_root_heading: true
            show_submodules: false
            heading_level: 2
            show_if_no_docstring: false
            filters: public
            summary: true
