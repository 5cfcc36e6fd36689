"""Hesai PandarXT32 settings (``settings.yaml``) and the PTC tool that pushes them (``push``)."""
