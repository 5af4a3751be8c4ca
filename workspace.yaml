load_from:
  - python_module:
      module_name: gaussianfusion_assets.definitions
      location_name: gaussianfusion
      working_directory: .
