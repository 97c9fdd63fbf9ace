import ij.IJ;
import ij.Menus;
import java.io.BufferedReader;
import java.io.File;
import java.io.InputStreamReader;
import java.lang.reflect.Field;
import java.nio.charset.StandardCharsets;
import java.util.Hashtable;
import java.util.jar.JarFile;
import java.util.zip.ZipEntry;

/**
 * Runs an ImageJ 1.x macro headless (no display, no menu bar) with the commands of a plugin jar installed
 * from its plugins.config, as ImageJ's own Menus.installJarPlugin does when it scans the plugins folder
 * (plain ImageJ 1.x builds its menu bar, which needs a display, before it runs a command).
 * Usage: java -Djava.awt.headless=true -cp ij.jar:CKM_Client.jar HeadlessRunner.java JAR MACRO [ARG]
 */
public class HeadlessRunner {
    public static void main(String[] args) throws Exception {
        if (args.length < 2) {
            System.err.println("usage: HeadlessRunner PLUGIN.jar MACRO.ijm [ARG]");
            System.exit(2);
        }
        Field f = Menus.class.getDeclaredField("pluginsTable");
        f.setAccessible(true);
        @SuppressWarnings("unchecked")
        Hashtable<String, String> table = (Hashtable<String, String>) f.get(null);
        if (table == null) {
            table = new Hashtable<String, String>();
            f.set(null, table);
        }
        int n = 0;
        try (JarFile jar = new JarFile(new File(args[0]))) {
            ZipEntry e = jar.getEntry("plugins.config");
            if (e == null) throw new IllegalStateException(args[0] + " has no plugins.config");
            BufferedReader r = new BufferedReader(new InputStreamReader(jar.getInputStream(e), StandardCharsets.UTF_8));
            for (String line; (line = r.readLine()) != null; ) {
                line = line.trim();
                if (line.isEmpty() || line.startsWith("#")) continue;
                // menu, "Command", Class("arg")
                int q1 = line.indexOf('"'), q2 = line.indexOf('"', q1 + 1);
                if (q1 < 0 || q2 < 0) throw new IllegalStateException("bad plugins.config line: " + line);
                String command = line.substring(q1 + 1, q2);
                String cls = line.substring(line.indexOf(',', q2) + 1).trim();
                table.put(command, cls);
                System.out.println("installed command \"" + command + "\" -> " + cls);
                n++;
            }
        }
        if (n == 0) throw new IllegalStateException("plugins.config installs no command");
        // ImageJ runs macros in threads named "…_Macro$"; Macro.abort() relies on it to stop the macro.
        Thread.currentThread().setName("Run$_Macro$");
        String ret = IJ.runMacroFile(args[1], args.length > 2 ? args[2] : "");
        System.out.println("macro returned: " + ret);
        System.exit(0);
    }
}
