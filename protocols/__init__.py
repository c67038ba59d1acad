"""The protocol files shipped with ngsc-study, installed as the package ``study.protocols``.

``ngsc_2020.toml`` is the paper's study (`study.config.protocol.DEFAULT_PROTOCOL`).
"""
