"""Deploy files shipped with ctr-steer (package data ``ctr_common.deploys``): load one by name
with ``ctr_common.runtime.config.load_deploy("sim")``, or give ``ctr launch`` a path."""
