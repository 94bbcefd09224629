class AdaptiveThreshold: pass
class SurfDetector: pass
class SurfResult: pass
