"""FAVLA model core: configs (``favla.models.config``) and the pure-function model (``favla.models.model``)."""
