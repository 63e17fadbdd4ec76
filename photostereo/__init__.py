from photostereo.errors import PhotostereoError
__all__ = ["PhotostereoError"]
