"""Run usd-core's ARKit ComplianceChecker on one file and print its findings as JSON.

Run with a Python whose usd-core still ships ``UsdUtils.ComplianceChecker`` (<= 25.x; the
tests take it from DM4D_ARKIT_PYTHON): ``python dm4d_arkit_check.py FILE``. Prints
``{"errors": [...], "failed": [...], "warnings": [...], "shader_defs": bool}``;
``shader_defs`` says whether that usd-core knows UsdPreviewSurface's shader definition
(the usd-core 24.11 wheel does not ship usdShaders, so its ShaderPropertyTypeConformance
rule fails every UsdPreviewSurface, whatever the file).
"""

import json
import sys

from pxr import Sdr, Tf, UsdUtils


def main(path: str) -> None:
    try:
        shader_defs = bool(Sdr.Registry().GetShaderNodeByIdentifier("UsdPreviewSurface"))
    except Tf.ErrorException:  # 24.11's usdHydra discovery plugin lacks its shaderDefs.usda
        shader_defs = bool(Sdr.Registry().GetShaderNodeByIdentifier("UsdPreviewSurface"))
    checker = UsdUtils.ComplianceChecker(
        arkit=True, skipARKitRootLayerCheck=False, rootPackageOnly=False
    )
    checker.CheckCompliance(path)
    print(
        json.dumps(
            {
                "errors": list(checker.GetErrors()),
                "failed": list(checker.GetFailedChecks()),
                "warnings": list(checker.GetWarnings()),
                "shader_defs": shader_defs,
            }
        )
    )


if __name__ == "__main__":
    main(sys.argv[1])
