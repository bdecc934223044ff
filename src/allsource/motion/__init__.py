"""Motion models that belong to no sensor (constant velocity): below the core,
which defaults to one, and the plugins, which bridge their own with one."""
