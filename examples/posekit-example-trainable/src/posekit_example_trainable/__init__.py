"""An example third-party trainable detector for posekit: Mask R-CNN on a MobileNetV3-Large FPN.

Three modules, as any trainable detector needs:

* :mod:`.plugin`: the registration record (``posekit_plugins`` hook, the package's
  ``posekit`` entry point), carrying a :class:`posekit.Trainable` capability;
* :mod:`.model`: the network's builder and export head (a
  :class:`posekit.training.models.Architecture`), imported only to build a network;
* :mod:`.detector`: the detector plugin, posekit's learned detector under its own name.

Once installed, ``posekit train-detector --detector maskrcnn-mobilenet``, ``posekit
detect``, ``posekit select`` and ``posekit run`` take it like the built-ins.
"""
