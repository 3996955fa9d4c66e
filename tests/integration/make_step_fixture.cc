// Writes a STEP solid with known geometry for the end-to-end tests: a 40 x 30 x 20 mm box with a
// through hole of radius 5 mm along z at (20, 15). Made by OpenCASCADE, as another CAD tool would.
#include <BRepAlgoAPI_Cut.hxx>
#include <BRepPrimAPI_MakeBox.hxx>
#include <BRepPrimAPI_MakeCylinder.hxx>
#include <STEPControl_Writer.hxx>
#include <gp_Ax2.hxx>

#include <cstdio>

int main(int argc, char** argv) {
  if (argc != 2) {
    std::fprintf(stderr, "usage: make_step_fixture OUT.step\n");
    return 2;
  }
  const TopoDS_Shape box = BRepPrimAPI_MakeBox(40.0, 30.0, 20.0).Shape();
  const TopoDS_Shape hole =
      BRepPrimAPI_MakeCylinder(gp_Ax2(gp_Pnt(20, 15, -1), gp_Dir(0, 0, 1)), 5.0, 22.0).Shape();
  BRepAlgoAPI_Cut cut(box, hole);
  if (!cut.IsDone()) return 1;
  STEPControl_Writer writer;
  if (writer.Transfer(cut.Shape(), STEPControl_AsIs) != IFSelect_RetDone) return 1;
  return writer.Write(argv[1]) == IFSelect_RetDone ? 0 : 1;
}
