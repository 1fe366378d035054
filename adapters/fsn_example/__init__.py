"""The example backbone of fsn-plugin and its adapter (the demo's model and the adapter tutorial)."""
