load_from:
  - python_module:
      module_name: cm3d_pipeline.definitions
      working_directory: .
