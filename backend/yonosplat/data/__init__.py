"""Training data: dataset formats and view sampling.

    re10k.py       RealEstate10K chunks (pixelSplat layout) and evaluation indices
    nerfstudio.py  nerfstudio / DL3DV scene folders (transforms.json + images/)
    scenes.py      SceneRecord, the representation both readers return
    sampling.py    farthest-point context sampling within a frame gap, target choice
    dataset.py     the torch Dataset for training (layout detection, crops, normalisation, flips)
    procedural.py  fast ray-cast training scenes in torch (the lead's; written as RE10K chunks)
    packing.py     ScenePacker: finished Blender render folders -> RE10K chunks and nerfstudio scenes

Synthetic data comes from ``yonosplat make-data`` (commands/make_data.py), which renders
with Blender in a child process (the separate yonosplat-datagen package, datagen/ in a
checkout) and packs them into both formats (packing.py).
"""
