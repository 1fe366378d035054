"""HiVT for fsn-plugin: an implementation on current libraries, its data transform and the adapter
(which also serves an official HiVT checkout, see :mod:`fsn_hivt.official`)."""
