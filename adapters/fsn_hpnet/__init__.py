"""HPNet for fsn-plugin: an implementation on current libraries, its data transform and an importer for
an official checkout (:mod:`fsn_hpnet.official`)."""
