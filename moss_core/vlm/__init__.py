"""Pretrained vision-language-model parts that produce h_t for an action expert.

    requirements   the optional ``[vlm]`` extra (transformers, sentencepiece), imported lazily
    images         pi0's image preprocessing: resize with padding to 224, values in [-1, 1]
    tokenizer      PaliGemma's SentencePiece prompt tokenizer, from a given model file
    paligemma      the ``paligemma`` backbone: SigLIP vision tower + projector + scaled token
                   embedding -> the prefix tokens pi0's language model attends over
    conversion     LeRobot pi0 checkpoint keys <-> the backbone's parameters

Nothing here imports ``transformers`` at module import time, so the entry point resolves
(``moss list``) in a core install; building a backbone asks for the extra.
"""
